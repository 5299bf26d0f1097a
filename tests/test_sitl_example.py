"""examples/sitl.toml is a configuration mavquad-sitl really runs with, as documented."""

import json
import subprocess
import sys
import time
from pathlib import Path

from mavquad.loopback import free_udp_port, stop
from sitl.config import build_config, read_toml
from sitl.simulated_vehicle import build_noise, build_wind

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sitl.toml"
SITL = str(Path(sys.executable).parent / "mavquad-sitl")
START_TIMEOUT_S = 15.0  # the first stats write; imports alone take ~0.5 s on an idle machine


def test_example_sets_what_it_says():
    config = build_config(read_toml(EXAMPLE), {})
    assert (config.profile, config.gcs, config.seed) == ("px4", "none", 7)
    assert build_noise(config).sigmas[0] == 0.005
    wind = build_wind(config)
    # the gust peaks at its middle (8.5 s) on top of the constant wind
    assert abs(wind.velocity_ned(0.0)[0] - 1.0) < 1.0  # turbulence about 1 m/s north
    assert wind.velocity_ned(8.5)[0] > wind.velocity_ned(0.0)[0]


def test_sitl_runs_with_the_example(tmp_path):
    stats = tmp_path / "stats.json"
    port = free_udp_port()
    command = [SITL, "--config", str(EXAMPLE), "--offboard", f"udpout:127.0.0.1:{port}"]
    sitl = subprocess.Popen([*command, "--stats-file", str(stats)], stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not stats.exists() and sitl.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert stats.exists(), sitl.stderr.read() if sitl.poll() is not None else "no stats"
        written = json.loads(stats.read_text())
        assert written["profile"] == "px4" and written["lockstep"] is False
    finally:
        assert stop(sitl) == 0
