"""`grind plant` / `grind-plant`: the plant emulator as a standalone process (or a systemd service).

    grind plant CONFIG [--set KEY=VALUE ...] [--out DIR] [--rerun off|save PATH|connect URL]
    grind-plant --config CONFIG ...            (the same; the form the systemd unit uses)

Exit codes as `grind` (grind/cli.py): 0 ok, 2 bad config or usage, 3 stopped by a fault (status in
plant_metrics.json), 4 the controller was lost, 130 interrupted (SIGTERM/SIGINT: the loop stops at
its next cycle and the outputs are written).
"""

from __future__ import annotations

import argparse
import sys

ROLE = "plant"


def add_args(ap: argparse.ArgumentParser) -> None:
    """The arguments of `grind plant` (shared with grind.live_cli)."""
    ap.add_argument("config", nargs="?", help="scenario YAML file")
    ap.add_argument("--config", dest="config_opt", metavar="CONFIG", help="scenario YAML file (service form)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key, e.g. --set transport.clock=controller (repeatable)")
    ap.add_argument("--out", help="output directory (default runs/<scenario name>)")
    ap.add_argument("--rerun", nargs="+", metavar=("MODE", "ARG"),
                    help="telemetry sink: off | save PATH | connect URL (default: the config's telemetry)")


def run(args) -> int:
    """Load the config (ConfigError propagates: the caller prints it and exits 2) and run the daemon."""
    from grind.live_cli import load_args_config, make_telemetry, run_daemon  # the CLI layer: config + overrides
    from plant_emulator.daemon import PlantDaemon

    cfg, out = load_args_config(args)
    tel = make_telemetry(cfg, getattr(args, "rerun", None), ROLE, out)
    return run_daemon(ROLE, PlantDaemon(cfg, out, telemetry=tel))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="grind-plant", description="Grinding HIL plant emulator (live process)")
    add_args(ap)
    args = ap.parse_args(argv)
    from hil_core.config import ConfigError

    try:
        return run(args)
    except ConfigError as e:
        print(f"grind-plant: config error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
