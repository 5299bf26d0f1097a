"""Counts of input the SITL refused or ignored, by kind, for the log and for STATUSTEXT."""

from __future__ import annotations

REJECTED = "rejected_"  # prefix of the kinds a pilot is told about (bad setpoints)


class Counters:
    """A dict of kind -> count that remembers what was last reported."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self._reported: dict[str, int] = {}

    def add(self, kind: str) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1

    def rejected(self) -> dict[str, int]:
        return {k: v for k, v in self.counts.items() if k.startswith(REJECTED)}

    def rejected_changed(self) -> bool:
        return self.rejected() != self._reported

    def rejected_text(self) -> str:
        """e.g. 'Rejected setpoints: nan=2 range=1' (marks them reported)."""
        self._reported = self.rejected()
        items = " ".join(
            f"{k.removeprefix(REJECTED)}={v}" for k, v in sorted(self._reported.items())
        )
        return f"Rejected setpoints: {items}"

    def summary(self) -> str:
        return " ".join(f"{k}={v}" for k, v in sorted(self.counts.items())) or "none"
