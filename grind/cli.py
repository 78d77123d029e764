"""`grind` command line: sim, sweep, analyze, laws, elements, plant, controller, up, report, can-budget, keygen, doctor.

Exit codes: 0 ok, 2 bad config or usage, 3 run stopped by a fault or instability (see metrics.json
`status`), 4 the peer process was lost, 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

from grind.args import add_plant_arg, make_out_dir
from hil_core.config import ConfigError
from hil_core.config_load import load_config
from hil_core.node import ExitCode


def _add_config_args(sp: argparse.ArgumentParser) -> None:
    sp.add_argument("config", help="scenario YAML file")
    sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key, e.g. --set control.kn=1.0 (repeatable)")
    add_plant_arg(sp)


def cmd_sim(args) -> int:
    from grind.sim import simulate, write_outputs

    if args.rerun and (args.rerun[0] not in ("off", "save", "connect") or len(args.rerun) > 2
                       or (args.rerun[0] == "off" and len(args.rerun) > 1)):
        raise ConfigError("--rerun", f"expected off | save [PATH] | connect [URL], got {' '.join(args.rerun)!r}")

    cfg = load_config(args.config, args.set)
    out = make_out_dir(args.out if args.out else Path("runs") / cfg.scenario.name)
    res = simulate(cfg, progress=not args.quiet)
    write_outputs(res, out, plots=not args.no_plots)
    m = res.metrics
    print(summary_table(m))
    print(f"wrote {out}/metrics.json, timeseries.csv" + ("" if args.no_plots else ", plots.png"))
    if args.rerun and args.rerun[0] != "off":
        from grind.sim_rerun import log_sim

        print(f"rerun: {log_sim(res, args.rerun, str(out / 'recording.rrd'))}")
    return ExitCode.OK if m["status"] == "ok" else ExitCode.FAULT


def summary_table(m: dict) -> str:
    rows = [("status", m.get("status"))]
    for i, p in enumerate(m.get("passes", [])):
        rows.append((f"pass {i + 1}", ""))
        for k in ("fn_nominal_N", "fn_max_N", "fn_feature_median_N", "fn_feature_min_N", "fn_feature_std_N",
                  "feature_height_mm", "feature_removed_mm", "feature_remaining_mm", "kn_active_fraction",
                  "position_error_max_mm", "fn_overshoot_pct", "gouge_max_mm", "contact_loss_ms"):
            v = p.get(k)
            rows.append((f"  {k}", "-" if v is None else f"{v:.4g}"))
    for k in ("control_period_s", "sim_time_s", "wall_time_s", "realtime_factor"):
        if k in m:
            rows.append((k, m[k]))
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)


def cmd_analyze(args) -> int:
    from grind.analyze import analyze, format_report

    cfg = load_config(args.config, args.set)
    a = analyze(cfg)
    print(json.dumps(a, indent=2) if args.json else format_report(a))
    return ExitCode.OK


def cmd_can_budget(args) -> int:
    """Bus load and worst-case response times for the config's control rate (all four standard setups),
    then the configured bus itself: exit 3 if it would be overloaded (the daemons refuse it too)."""
    from protocol import can_budget

    cfg = load_config(args.config, args.set)
    rate = 1.0 / cfg.control.period_s
    mac = cfg.security.mode == "mac"
    can_budget.main(["--rate", f"{rate:g}", "--security", cfg.security.mode] + (["--json"] if args.json else []))
    can = cfg.transport.can
    try:
        can_budget.check_budget(rate, can.bitrate_bps, can.layout, can.data_bitrate_bps if can.layout == "fd" else None,
                                mac=mac)
    except can_budget.BudgetError as e:
        print(f"configured bus: OVERLOADED: {e}", file=sys.stderr if args.json else sys.stdout)
        return ExitCode.FAULT
    # with --json the verdict goes to stderr: stdout stays one JSON document
    print(f"configured bus ({can.layout}, {can.bitrate_bps / 1e6:g} Mbit/s, security {cfg.security.mode}): "
          "within budget", file=sys.stderr if args.json else sys.stdout)
    return ExitCode.OK


def cmd_keygen(args) -> int:
    from protocol.security import write_key_file

    try:
        print(f"wrote {write_key_file(args.path)} (mode 0600)")
    except OSError as e:
        raise ConfigError("<path>", f"cannot create {args.path}: {e.strerror}") from None
    return ExitCode.OK


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="grind", description="Adaptive hybrid position/force control for grinding: "
                                 "offline simulator, analysis, and the live HIL processes.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sp = sub.add_parser("sim", help="offline lockstep simulation")
    _add_config_args(sp)
    sp.add_argument("--out", help="output directory (default runs/<scenario name>)")
    sp.add_argument("--no-plots", action="store_true")
    sp.add_argument("--quiet", action="store_true", help="no progress lines")
    sp.add_argument("--rerun", nargs="+", metavar=("MODE", "ARG"), default=None,
                    help="also send the run to Rerun: off (default) | save [PATH] (default OUT/recording.rrd) | "
                    "connect [URL]")
    sp.set_defaults(func=cmd_sim)
    sp = sub.add_parser("analyze", help="contact stiffness, normal mass and discrete-time stability of kn")
    _add_config_args(sp)
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=cmd_analyze)
    sp = sub.add_parser("can-budget", help="CAN bus load and worst-case frame response times for a config")
    _add_config_args(sp)
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=cmd_can_budget)
    sp = sub.add_parser("keygen", help="write a fresh run key (mode 0600) for security.key_path")
    sp.add_argument("path", help="key file to create (must not exist)")
    sp.set_defaults(func=cmd_keygen)
    from grind import sweep

    sweep.register(sub, _add_config_args)
    from grind import doctor

    doctor.register(sub)
    from grind import campaign

    campaign.register(sub)
    from grind import report

    report.register(sub)
    from grind import laws_cli

    laws_cli.register(sub)
    from grind import elements_cli

    elements_cli.register(sub)
    _register_optional(sub)
    return ap


def _register_optional(sub) -> None:
    """Subcommands of the live system register here (kept apart so `sim` works without them)."""
    try:
        from grind import live_cli
    except ImportError:
        return
    live_cli.register(sub, _add_config_args)


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"grind: config error: {e}", file=sys.stderr)
        return ExitCode.CONFIG
    except KeyboardInterrupt:
        return ExitCode.INTERRUPTED
    except BrokenPipeError:
        # `grind ... | head`: the reader has gone; the rest of the output goes nowhere, quietly
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (AttributeError, OSError, ValueError):
            pass
        return 128 + signal.SIGPIPE


if __name__ == "__main__":
    sys.exit(main())
