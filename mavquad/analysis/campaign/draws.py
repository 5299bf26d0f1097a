"""One flight's drawn parameters, from the campaign seed and the flight's index alone.

Flight `index` owns `SeedSequence(seed, spawn_key=(index, ...))`: no flight's draws depend on
how many flights ran before it, on which worker, or in what order; and each quantity has its
own stream, so drawing one more quantity leaves the others' values as they were.
"""

from __future__ import annotations

import numpy as np

from mavquad.analysis.campaign.spec import QUANTITIES, Draw, Spec

# spawn_key (index, stream number, ...); "sitl": the seed of a flight over MAVLink
STREAMS = ("draws", "sensors", "turbulence", "loss", "sitl")


def _generator(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


def stream_seed(seed: int, index: int, stream: str) -> int:
    """An integer seed for one random stream of a flight (for seeded plug-ins that take ints)."""
    return int(_generator(seed, index, STREAMS.index(stream)).integers(2**63))


def loss_generator(seed: int, index: int) -> np.random.Generator:
    """The generator that decides which telemetry samples of flight `index` are lost."""
    return _generator(seed, index, STREAMS.index("loss"))


def _sample(draw: Draw, rng: np.random.Generator) -> float:
    """One value of a distribution."""
    if draw.kind == "constant":
        return draw.args[0]
    if draw.kind == "uniform":
        value = rng.uniform(*draw.args)
    elif draw.kind == "normal":
        value = rng.normal(*draw.args)
    else:
        value = draw.args[int(rng.integers(len(draw.args)))]
    return float(np.clip(value, *draw.clip))


def draw_parameters(spec: Spec, index: int) -> dict[str, float]:
    """Every quantity of flight `index`: drawn where the spec names it, its default elsewhere."""
    values = {}
    for number, (name, default) in enumerate(QUANTITIES.items()):
        draw = spec.draws.get(name)
        rng = _generator(spec.seed, index, STREAMS.index("draws"), number)
        values[name] = default if draw is None else _sample(draw, rng)
    return values
