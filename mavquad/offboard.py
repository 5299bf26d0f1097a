"""`mavquad fly`: the offboard controller daemon (being written)."""


def add_arguments(parser) -> None:
    parser.add_argument("--connect", required=True)


def run_from_args(args) -> int:
    raise ValueError("mavquad fly is not available yet")
