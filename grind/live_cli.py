"""The live subcommands of `grind`: plant, controller, up; and the shell both live processes share.

`register(sub, add_config_args)` is called by grind.cli._register_optional. The console scripts
grind-plant and grind-controller (the systemd units' ExecStart) are `plant_main` / `controller_main`
here: the same arguments, the same config + overrides, --rerun sink, logging and signals.
"""

from __future__ import annotations

import logging
import signal
import sys
from pathlib import Path

from grind.args import add_plant_arg, make_out_dir
from hil_core.config import Config, ConfigError

DAEMONS = {
    "plant": ("plant_emulator.daemon", "PlantDaemon",
              "the plant emulator as a live process (arm, grinding, workpiece, F/T sensor)"),
    "controller": ("controller.daemon", "ControllerDaemon",
                   "the controller daemon as a live process (the paper's control law)"),
}


def add_daemon_args(ap) -> None:
    """The arguments of `grind plant` / `grind controller` and of the grind-plant / grind-controller services."""
    ap.add_argument("config", nargs="?", help="scenario YAML file")
    ap.add_argument("--config", dest="config_opt", metavar="CONFIG", help="scenario YAML file (service form)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key, e.g. --set transport.clock=controller (repeatable)")
    ap.add_argument("--out", help="output directory (default runs/<scenario name>)")
    add_plant_arg(ap)
    ap.add_argument("--rerun", nargs="+", metavar=("MODE", "ARG"),
                    help="telemetry sink: off | save [PATH] | connect [URL] (default: the config's telemetry)")


def run_role(role: str, args) -> int:
    """Load the config (a ConfigError propagates: the caller prints it and exits 2) and run that daemon.

    Exit codes as `grind` (grind/cli.py): 0 ok, 2 bad config or usage, 3 stopped by a fault (status in
    the metrics file), 4 the peer was lost, 130 interrupted (SIGTERM/SIGINT: outputs are still written).
    """
    import importlib

    module, cls, _ = DAEMONS[role]
    daemon_cls = getattr(importlib.import_module(module), cls)
    cfg, out = load_args_config(args)
    tel = make_telemetry(cfg, getattr(args, "rerun", None), role, out)
    return run_daemon(role, daemon_cls(cfg, out, telemetry=tel))


def service_main(role: str, argv: list[str] | None = None) -> int:
    """`grind-plant` / `grind-controller` (the form the systemd units use): `--config CONFIG ...`."""
    import argparse

    ap = argparse.ArgumentParser(prog=f"grind-{role}", description=f"Grinding HIL: {DAEMONS[role][2]}")
    add_daemon_args(ap)
    args = ap.parse_args(argv)
    try:
        return run_role(role, args)
    except ConfigError as e:
        print(f"grind-{role}: config error: {e}", file=sys.stderr)
        return 2


def plant_main(argv: list[str] | None = None) -> int:
    return service_main("plant", argv)


def controller_main(argv: list[str] | None = None) -> int:
    return service_main("controller", argv)


def register(sub, add_config_args) -> None:
    for role, (_, _, help_text) in DAEMONS.items():
        sp = sub.add_parser(role, help=help_text)
        add_daemon_args(sp)
        sp.set_defaults(func=lambda args, role=role: run_role(role, args))
    sp = sub.add_parser("up", help="run plant and controller as two processes, then print a summary")
    add_config_args(sp)
    sp.add_argument("--duration", type=float, metavar="S", help="stop both after S seconds of the run")
    sp.add_argument("--out", help="output directory (default runs/<scenario name>)")
    sp.add_argument("--rerun", nargs="+", metavar=("MODE", "ARG"),
                    help="telemetry: off | save [PATH] | connect [URL] (default: save, merged into recording.rrd)")
    sp.add_argument("--viewer", action="store_true", help="start a local Rerun web viewer and stream to it")
    sp.set_defaults(func=_cmd_up)


def _cmd_up(args) -> int:
    from grind.launcher import cmd_up  # the launcher is only needed for `up`

    return cmd_up(args)


def load_args_config(args) -> tuple[Config, Path]:
    """(config with --set overrides, output directory) from the parsed plant/controller arguments."""
    from hil_core.config_load import load_config

    path = args.config_opt or args.config
    if args.config_opt and args.config and args.config_opt != args.config:
        raise ConfigError("<args>", "give the config once (positional or --config)")
    if not path:
        raise ConfigError("<args>", "a config file is required (positional or --config)")
    cfg = load_config(path, args.set)
    out = make_out_dir(args.out if args.out else Path("runs") / cfg.scenario.name)
    return cfg, out


def telemetry_config(cfg: Config, rerun: list[str] | None, out: Path | None = None):
    """cfg.telemetry with the --rerun choice applied (re-validated: a bad URL is a ConfigError).
    `--rerun save` without a path, with the config's default path, saves into the output directory."""
    from pydantic import ValidationError

    from hil_core.telemetry import TelemetryConfig

    data = cfg.telemetry.model_dump()
    if rerun and rerun[0] == "save" and len(rerun) == 1 and out is not None and \
            data["path"] == TelemetryConfig.model_fields["path"].default:
        data["path"] = str(out / data["path"])
    if rerun:
        mode, rest = rerun[0], rerun[1:]
        if mode not in ("off", "save", "connect") or len(rest) > 1 or (mode == "off" and rest):
            raise ConfigError("--rerun", f"expected off | save [PATH] | connect [URL], got {' '.join(rerun)!r}")
        data["sink"] = mode
        if rest:
            data["path" if mode == "save" else "url"] = rest[0]
    try:
        return TelemetryConfig.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        raise ConfigError("telemetry." + ".".join(str(x) for x in err["loc"]) if err["loc"] else "telemetry",
                          err["msg"]) from None


def make_telemetry(cfg: Config, rerun: list[str] | None, process: str, out: Path | None = None):
    """A hil_core.telemetry.Telemetry for this process, or None when the sink is off."""
    tc = telemetry_config(cfg, rerun, out)
    if tc.sink == "off":
        return None
    from hil_core.telemetry import GRIND_BLUEPRINT, Telemetry

    # the plant sends the viewer layout for both; the telemetry process builds it (no rerun import here)
    tel = Telemetry(tc, process, blueprint=GRIND_BLUEPRINT if process == "plant" else None)
    if process == "plant":
        try:
            from hil_core.blueprint import scene_params

            tel.log_scene(scene_params(cfg))  # static: the 2D views' axes and the workpiece wall
        except Exception as e:  # a layout problem must not cost the run
            logging.getLogger(process).warning("no Rerun scene: %s", e)
    return tel


def run_daemon(role: str, daemon) -> int:
    """Logging, SIGTERM/SIGINT -> daemon.stop_requested, then daemon.run() (its exit code)."""
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s", stream=sys.stderr, force=True)
    # apply_rt's own line is part of the daemon's start line; keep only its errors
    logging.getLogger("hil_core.rt").setLevel(logging.ERROR)

    def on_signal(signum, _frame):
        if daemon.stop_requested is None:
            daemon.stop_requested = signal.Signals(signum).name

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        return daemon.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
