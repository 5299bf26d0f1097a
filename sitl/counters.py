"""Counts of what the SITL accepted, rejected (by what and why) or failed at, for logs and JSON."""

from __future__ import annotations

LABELS = {
    "setpoint": "setpoints",
    "command": "commands",
    "setup_signing": "SETUP_SIGNING",
    "param": "parameter requests",
    "mission": "mission list requests",
}


class Counters:
    """accepted: what -> count; rejected: what -> kind -> count; events: name -> count.

    `what` is "setpoint", "command", "setup_signing", "param" or "mission"; kinds say why,
    e.g. nan, range, quaternion, other_target, unsupported, denied, rate_limited.
    """

    def __init__(self) -> None:
        self.accepted: dict[str, int] = {}
        self.rejected: dict[str, dict[str, int]] = {}
        self.events: dict[str, int] = {}

    def accept(self, what: str) -> None:
        self.accepted[what] = self.accepted.get(what, 0) + 1

    def reject(self, what: str, kind: str) -> None:
        kinds = self.rejected.setdefault(what, {})
        kinds[kind] = kinds.get(kind, 0) + 1

    def add(self, event: str) -> None:
        self.events[event] = self.events.get(event, 0) + 1

    def rejection_lines(self) -> dict[str, str]:
        """One text per `what`, e.g. {'setpoint': 'Rejected setpoints: nan=2 range=1'}."""
        return {
            what: f"Rejected {LABELS.get(what, what)}: {pairs(kinds)}"
            for what, kinds in sorted(self.rejected.items())
        }

    def summary(self) -> str:
        """One line for the log: accepted, rejected by kind, events."""
        parts = [f"accepted {pairs(self.accepted)}"] if self.accepted else []
        parts += [f"{what} {pairs(kinds)}" for what, kinds in sorted(self.rejected.items())]
        if self.events:
            parts.append(pairs(self.events))
        return " | ".join(parts) or "none"

    def as_dict(self) -> dict:
        return {
            "accepted": dict(self.accepted),
            "rejected": {what: dict(kinds) for what, kinds in self.rejected.items()},
            "events": dict(self.events),
        }


def pairs(counts: dict[str, int]) -> str:
    """'a=1 b=2', sorted by name."""
    return " ".join(f"{k}={v}" for k, v in sorted(counts.items()))
