"""`mavquad-sitl`: a simulated quadcopter autopilot on MAVLink (see docs/PROTOCOL.md).

Bad arguments or configuration end with one line on stderr and exit status 2, never a
traceback; SIGINT and SIGTERM shut it down cleanly with exit status 0.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys

from mavquad.core.vehicle import load_vehicle
from mavquad.mavlink.signing import load_key
from sitl.config import TABLE_FLAG_HELP, TABLE_FLAGS, build_config, option_fields, read_toml
from sitl.plants import vehicle_file
from sitl.server import SitlServer

EXIT_USAGE = 2
PROG = "mavquad-sitl"


class _Parser(argparse.ArgumentParser):
    """argparse, but an error is one line (no usage block)."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """Flags generated from SitlConfig, so a flag, its TOML key and its default never drift."""
    parser = _Parser(
        prog=PROG, description=__doc__.splitlines()[0], argument_default=argparse.SUPPRESS
    )
    parser.add_argument("--config", metavar="FILE", help="TOML file with any of these settings")
    for f in option_fields():
        flag = "--" + f.name.replace("_", "-")
        help_text = f"{f.metadata['help']} (default: {f.default!r})"
        if isinstance(f.default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, help=help_text)
        elif isinstance(f.default, tuple):
            parser.add_argument(
                flag, type=float, nargs=len(f.default), metavar=("N", "E", "D"), help=help_text
            )
        else:
            parser.add_argument(flag, type=type(f.default), help=help_text)
    for name in TABLE_FLAGS:
        flag = "--" + name.replace("_", "-")
        if name == "wind_ned":
            parser.add_argument(
                flag, type=float, nargs=3, metavar=("N", "E", "D"), help=TABLE_FLAG_HELP[name]
            )
        else:
            parser.add_argument(flag, type=float, help=TABLE_FLAG_HELP[name])
    return parser


async def _serve(server: SitlServer) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await server.run(stop)
    logging.getLogger("sitl").info("stopped")
    return 0


def main(argv=None) -> int:
    values = vars(build_parser().parse_args(argv))
    config_path = values.pop("config", None)
    try:
        config = build_config(read_toml(config_path) if config_path else {}, values)
        logging.basicConfig(
            level=config.log_level_number,
            format="%(asctime)s %(levelname)s %(name)s: %(message)s",
            stream=sys.stderr,
        )
        key = load_key(config.signing_key) if config.signing_key else None
        server = SitlServer(config, load_vehicle(vehicle_file(config)), signing_key=key)
        return asyncio.run(_serve(server))
    except (ValueError, OSError) as exc:  # VehicleError is a ValueError
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
