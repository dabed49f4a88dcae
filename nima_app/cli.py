"""The ``nima`` command.

Subcommands:
  identify   NIMA offline on a CSV recording, as the follower and the leader would run it
  synth      write a recording of the simulated tissue (known nonlinear impedance)
  compare    offline: NIMA, IMA, gates and motion definitions on a synthetic recording
  eval       NIMA vs IMA vs DFR in the closed-loop lab at several round-trip delays (the thesis' comparison)
  follower   the follower service (zenoh)
  leader     the leader service (zenoh)
  calibrate  the follower's gravity/offset model, or the frames of two sensors
  train-tfe  train the tip-force extractor network and export it for the follower
  tfe-data   a follower's session recording (with record_sensor) as a training set for train-tfe
  monitor    watch an arm's keys and log them to rerun
  relay      a TCP relay that delays a link
  replay     a session recording: summary, plot, rerun file
  estop      emergency stop of every arm
  devices    the device backends: dependency present, device answering
  demo       follower and leader as processes over zenoh on loopback
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from nima_app.arg_types import fraction, non_negative, non_negative_int, positive, parse_seeds, positive_int, positive_list
from nima_app.offline_cli import add_method_options, offline_config, run_with_progress, summarize
from nima_app.round_trip_flags import retire, retire_one_way, retire_renamed
from shared.pool import available_cpus

EXIT_BAD_INPUT = 2
EXIT_DEVICE_MISSING = 1
"""``nima devices``: a device named by --bota-port, --dynamixel-port or --kinova-ip did not answer."""


def _servo_ids(text: str) -> tuple[int, ...]:
    try:
        ids = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"servo ids must look like 1,2,3,4, got {text!r}") from None
    if not ids or any(not 0 <= i <= 252 for i in ids):
        raise argparse.ArgumentTypeError(f"servo ids must lie in 0..252, got {text!r}")
    return ids


def _arm_names(text: str) -> tuple[str, ...]:
    from shared import keys

    names = tuple(part.strip() for part in text.split(",") if part.strip())
    if not names or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"arms must be distinct comma-separated names, got {text!r}")
    for name in names:
        try:
            keys.motion(name)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return names


def cmd_identify(args: argparse.Namespace) -> int:
    from nima_app.recording_csv import RecordingError, read_recording, rendered_writer, write_all_atomically

    try:
        rec = read_recording(args.input)
        config = offline_config(args)
    except (RecordingError, ValueError) as exc:
        print(f"nima identify: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    result = run_with_progress(rec, config, "identify")
    summary = summarize(rec, result, args)
    summary["input"] = str(args.input)
    jobs = [(args.output, rendered_writer(rec.t_s, result.force_n, result.orders))]
    if args.json:
        jobs.append((args.json, lambda h: json.dump(summary, h, indent=2)))
    try:
        write_all_atomically(jobs)  # both files or neither
    except OSError as exc:
        print(f"nima identify: error: cannot write output: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    hist = summary["order_histogram"]["all"]
    print(f"{summary['rows']} rows, {summary['windows']} windows; chosen N=1..5: {hist}; "
          f"nonlinear {summary['nonlinear_fraction']:.0%}; MAE {summary['mae_n']:.4f} N (against {summary['reference']})")
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from follower.tissues import tissue_named
    from follower.world import PHASES, synthesize
    from nima_app.recording_csv import write_recording

    try:
        tissue = tissue_named(args.tissue)
    except ValueError as exc:
        print(f"nima synth: error: --tissue: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    rec = synthesize(seed=args.seed, noise_n=args.noise_n, rate_hz=args.rate_hz, tissue=tissue)
    extra = {f"true_f{a}_n": rec.true_force_n[:, i] for i, a in enumerate("xyz")}
    try:
        write_recording(args.output, rec.t_s, rec.pos_m, rec.force_n, rec.held, np.array(PHASES)[rec.phase], extra)
    except OSError as exc:
        print(f"nima synth: error: cannot write {args.output}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"wrote {len(rec.t_s)} samples ({rec.t_s[-1]:.1f} s, noise {args.noise_n} N) to {args.output}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from nima_app.compare import run_compare

    return run_compare(Path(args.out), seed=args.seed, round_trip_s=args.round_trip_s, jobs=args.jobs)


def _stop_on_signals():
    """An event set by SIGINT or SIGTERM (Ctrl-C, ``docker stop``): the service's loop ends as
    if its duration had passed, so devices close, recordings get their footer and ``--stats``
    is written.

    Once the process is exiting (``atexit``: its work is done and written), both signals are
    ignored: the interpreter's own teardown (zenoh's, numba's) puts the default handlers back,
    and a stop asked for then, by a supervisor that saw the service still running, killed a
    process that was already stopping (exit −2 instead of 0). SIGKILL still ends it."""
    import atexit
    import signal
    import threading

    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    atexit.register(lambda: [signal.signal(signum, signal.SIG_IGN) for signum in (signal.SIGINT, signal.SIGTERM)])
    return stop


def _trusted_names(args: argparse.Namespace, prog: str) -> dict[str, tuple[str, ...]]:
    """The certificate names ``prog`` takes as a leader's and as a follower's (``--tls-trust``
    names the other side of a service; the monitor names both)."""
    if prog == "follower":
        return {"leaders": tuple(args.tls_trust)}
    if prog == "leader":
        return {"followers": tuple(args.tls_trust)}
    if prog == "monitor":
        return {"leaders": tuple(args.tls_trust_leader), "followers": tuple(args.tls_trust_follower)}
    return {}


def _session_or_exit(args: argparse.Namespace, prog: str):
    """The zenoh session the flags describe, with ``prog``'s access rules (``shared/acl.py``),
    which ``shared.transport`` applies whenever TLS is configured, by flag, ``--config`` or
    ``--cfg``: only the certificates a program trusts command, feed or inform it."""
    from dataclasses import replace

    from shared.acl import access_control
    from shared.transport import open_session, options_from_args

    try:
        options = replace(options_from_args(args), access_control=access_control(prog, **_trusted_names(args, prog)))
        return open_session(options)
    except ValueError as exc:  # a bad endpoint, --cfg or --config, or a listen address taken: named in one line
        print(f"nima {prog}: error: {exc}", file=sys.stderr)
        return None


def _service_outputs_writable(args: argparse.Namespace, config, prog: str) -> bool:
    """Before the session opens: a service may run for hours before it writes ``--record`` or
    ``--stats``, so a path it could not write is refused now. Paths set in the TOML file or by
    ``--set`` are named by their setting."""
    problem = unwritable_output([("--record" if args.record else "record", config.record, False, True),
                                 ("--session-record" if args.session_record else "session_record", config.session_record,
                                  False, True),
                                 ("--stats", args.stats, False, True)])
    if problem:
        print(f"nima {prog}: error: {problem}", file=sys.stderr)
    return problem is None


def _service_config(args: argparse.Namespace, cls, section: str, flags: dict):
    """Defaults < the TOML file's [section] < --set overrides < explicit flags."""
    from shared.config import apply_overrides, build, load_toml

    data = load_toml(args.config_file).get(section, {}) if args.config_file else {}
    data = apply_overrides(data, args.set)
    data.update({k: v for k, v in flags.items() if v is not None})
    return build(cls, data, section)


def cmd_follower(args: argparse.Namespace) -> int:
    from follower.service import FollowerServiceConfig, run_follower
    from shared.config import ConfigError

    try:
        config = _service_config(args, FollowerServiceConfig, "follower",
                                 {"arm": args.arm, "method": args.method, "seed": args.seed, "duration_s": args.duration_s,
                                  "record": args.record, "publish": args.publish, "session_record": args.session_record})
    except ConfigError as exc:
        print(f"nima follower: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not _service_outputs_writable(args, config, "follower"):
        return EXIT_BAD_INPUT
    session = _session_or_exit(args, "follower")
    if session is None:
        return EXIT_BAD_INPUT
    from follower.rig import RigError

    stop = _stop_on_signals()
    with session, _live_view(args) as view:
        try:
            stats = run_follower(session, config, stop, on_status=view.update if view.enabled else None)
        except (ValueError, ImportError) as exc:  # a missing model file, a device SDK not installed
            print(f"nima follower: error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        except RigError as exc:  # a device failed; the arm was told to hold and everything closed
            print(f"nima follower: error: {exc}", file=sys.stderr)
            return 1
    _warn_if_degraded("follower", stats)
    _write_stats(args, stats)
    return 0


def cmd_leader(args: argparse.Namespace) -> int:
    from leader.devices.sim import HandConfig, SimDeviceConfig, SimHapticDevice, SimOperatorHand
    from leader.service import LeaderServiceConfig, run_leader
    from nima_app.scenario import SCENARIOS

    from shared.config import ConfigError

    try:
        config = _service_config(args, LeaderServiceConfig, "leader",
                                 {"arm": args.arm, "method": args.method, "duration_s": args.duration_s, "record": args.record,
                                  "session_record": args.session_record,
                                  "wait_follower_s": args.wait_follower_s})
    except ConfigError as exc:
        print(f"nima leader: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if config.scenario not in SCENARIOS:
        print(f"nima leader: error: scenario must be one of {', '.join(SCENARIOS)}, got {config.scenario!r}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not _service_outputs_writable(args, config, "leader"):
        return EXIT_BAD_INPUT
    session = _session_or_exit(args, "leader")
    if session is None:
        return EXIT_BAD_INPUT
    grip = None
    if config.device == "sim":
        task = SCENARIOS[config.scenario]()  # what the simulated operator does
        device, grip = SimHapticDevice(SimDeviceConfig(), SimOperatorHand(HandConfig(), task.path)), task.grip
    elif config.device == "omega":
        from leader.devices.omega import OmegaDevice, OmegaError

        device = OmegaDevice(config.omega)
        try:
            device.connect()  # before waiting for the follower: a missing SDK or handle is said at once
        except (ImportError, OmegaError) as exc:
            session.close()
            print(f"nima leader: error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    else:
        print(f"nima leader: error: device must be sim or omega, got {config.device!r}", file=sys.stderr)
        return EXIT_BAD_INPUT
    stop = _stop_on_signals()
    with session, _live_view(args) as view:
        try:
            stats = run_leader(session, config, device, grip=grip, stop=stop,
                               on_start=lambda: print(f"nima leader: follower found, haptic loop running on {config.arm}", flush=True),
                               on_status=view.update if view.enabled else None)
        except TimeoutError as exc:
            print(f"nima leader: error: {exc}", file=sys.stderr)
            return 1
    _warn_if_degraded("leader", stats)
    _write_stats(args, stats)
    return 0


def _live_view(args: argparse.Namespace):
    """The service's live view (``shared.console``), started before the loop raises its priority."""
    from shared.console import LiveView

    return LiveView(enabled=None if args.live == "auto" else args.live == "on")


def _warn_if_degraded(role: str, stats: dict) -> None:
    """A loop that fell short of its rate, or identification that fell behind, says so on
    stderr: figures from the run are not this setup's."""
    loop = stats["loop"]
    if loop["degraded"]:
        print(f"nima {role}: warning: the {loop['target_hz']:.0f} Hz loop was degraded "
              f"({'; '.join(loop['degraded_reasons'])}); figures from this run do not stand for the setup",
              file=sys.stderr)
    for reason in stats.get("identification", {}).get("degraded_reasons", ()):
        print(f"nima {role}: warning: {reason}; the leader rendered older models than this setup sends", file=sys.stderr)


def _write_stats(args: argparse.Namespace, stats: dict) -> None:
    if args.stats:
        from shared.files import write_json

        write_json(args.stats, stats)


def cmd_monitor(args: argparse.Namespace) -> int:
    try:
        from nima_app.monitor import MonitorConfig, limit_malloc_arenas, run_monitor

        limit_malloc_arenas()  # before rerun and zenoh start their threads
        import rerun  # noqa: F401
    except ImportError:
        print("nima monitor: error: rerun-sdk is not installed: pip install -e '.[viz]'", file=sys.stderr)
        return EXIT_BAD_INPUT
    session = _session_or_exit(args, "monitor")
    if session is None:
        return EXIT_BAD_INPUT
    with session:
        stats = run_monitor(session, MonitorConfig(arm=args.arm, rate_hz=args.rate_hz, duration_s=args.duration_s, rrd=args.rrd),
                            _stop_on_signals())
    print(f"nima monitor: logged {stats['logged']} frames; received {stats['received']}")
    _write_stats(args, stats)
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    if args.what == "gravity":
        return cmd_calibrate_gravity(args)
    from follower.frames import frame_experiment

    result = frame_experiment(seed=args.seed)
    print(f"frame calibration (thesis experiment 1, no trocar) from {result.pairs} force pairs, closed form (Kabsch):")
    print("  rotation tip-side sensor -> robot base:")
    for row in result.rotation:
        print("    " + "  ".join(f"{x:+.5f}" for x in row))
    r = result.residual_n
    print(f"  residual RMS x/y/z {r[0]:.4f}/{r[1]:.4f}/{r[2]:.4f} N; angle to the simulator's true rotation {result.angle_error_deg:.3f} deg")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"rotation": result.rotation.tolist(), "residual_n": r.tolist(),
                                              "pairs": result.pairs}, indent=2))
        print(f"wrote {args.out}")
    return 0


def cmd_calibrate_gravity(args: argparse.Namespace) -> int:
    if not args.out:
        print("nima calibrate: error: gravity needs --out FILE", file=sys.stderr)
        return EXIT_BAD_INPUT
    from follower.gravity import GravityModel, calibration_manoeuvre
    from follower.world import SurgicalWorld, WorldConfig, without_trocar

    # The simulated rig, the instrument out of the port (a seal at rest holds the shaft); a real
    # arm plugs in here by configuration.
    world = SurgicalWorld(without_trocar(WorldConfig()), seed=args.seed)
    fit_data = calibration_manoeuvre(world, duration_s=args.duration_s, seed=args.path_seed)
    check = calibration_manoeuvre(world, duration_s=max(args.duration_s / 2, 2.0), seed=args.path_seed + 1)
    model = GravityModel.fit(fit_data.roll, fit_data.pitch, fit_data.raw_n, args.columns)
    residual = check.raw_n - model.predict(check.roll, check.pitch)
    try:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        model.save(args.out)
    except OSError as exc:
        print(f"nima calibrate: error: cannot write {args.out}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    mae = np.mean(np.abs(residual), axis=0)
    print(f"gravity model ({args.columns} columns) from {len(fit_data.raw_n)} readings at rest; "
          f"roll {np.degrees(fit_data.roll.min()):.0f}..{np.degrees(fit_data.roll.max()):.0f} deg, "
          f"pitch {np.degrees(fit_data.pitch.min()):.0f}..{np.degrees(fit_data.pitch.max()):.0f} deg")
    print(f"  residual on {len(check.raw_n)} held-out readings: MAE x/y/z {mae[0]:.4f}/{mae[1]:.4f}/{mae[2]:.4f} N")
    print(f"wrote {args.out}")
    return 0


def _play_widths_um() -> str:
    from follower.tfe.features import HistorySpec

    return ",".join(f"{v * 1e6:g}" for v in HistorySpec.play_widths_m)


def cmd_train_tfe(args: argparse.Namespace) -> int:
    try:
        import torch  # noqa: F401
    except ImportError:
        print("nima train-tfe: error: torch is not installed: pip install -e '.[train]'", file=sys.stderr)
        return EXIT_BAD_INPUT
    from nima_app.train_tfe import run_train_tfe

    widths_m = tuple(v * 1e-6 for v in args.play_widths_um) if args.play_widths_um else None
    return run_train_tfe(args.out, args.json, args.data, args.quick, args.seed, args.with_velocity, args.split_block,
                         args.rate_hz, widths_m, args.jobs, rigs=args.rigs,
                         command=" ".join(["nima", *sys.argv[1:]]) if sys.argv[1:2] == ["train-tfe"] else None)


def cmd_tfe_data(args: argparse.Namespace) -> int:
    from nima_app.tfe_data import run_tfe_data

    return run_tfe_data(args.session, args.out)


def cmd_estop(args: argparse.Namespace) -> int:
    from nima_app.estop import send_estop

    session = _session_or_exit(args, "estop")
    if session is None:
        return EXIT_BAD_INPUT
    with session:
        reached = send_estop(session, args.wait_s)
    if reached:
        print("nima estop: emergency stop sent on nima/estop: followers hold their arms, leaders render no force")
        return 0
    print(f"nima estop: error: sent on nima/estop, but no follower or leader was reached within {args.wait_s:g} s",
          file=sys.stderr)
    return 1


def cmd_devices(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from nima_app.devices import ProbeOptions, as_json, print_table, probe_all

    options = ProbeOptions(bota_port=args.bota_port, dynamixel_port=args.dynamixel_port,
                           dynamixel_baudrate=args.dynamixel_baudrate, dynamixel_ids=args.dynamixel_ids)
    if args.kinova_ip:
        options = replace(options, kinova_ip=args.kinova_ip)
    results = probe_all(options)
    print_table(results)
    if args.json:
        from shared.files import write_json

        write_json(args.json, as_json(results))
    # Only a device named on the command line was asked for: the arm's factory address and the
    # handle's USB bus are tried anyway, and their absence is normal on most machines.
    asked = {backend: f"{flag} {value}" for backend, flag, value in
             (("bota-serial", "--bota-port", args.bota_port), ("dynamixel", "--dynamixel-port", args.dynamixel_port),
              ("kinova-gen3", "--kinova-ip", args.kinova_ip)) if value}
    failed = [asked[r.backend] for r in results if r.backend in asked and r.connects is not True]
    if failed:
        print(f"nima devices: error: no answer from {', '.join(failed)} (see the table)", file=sys.stderr)
        return EXIT_DEVICE_MISSING
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from nima_app.services_demo import run_services_demo

    return run_services_demo(duration_s=args.duration_s, method=args.method, seed=args.seed, json_path=args.json,
                             out_dir=Path(args.out), round_trip_s=args.round_trip_s, publish=args.publish, arms=args.arms)


def parse_round_trips(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"round trips must look like 0,0.05,0.3,1.0, got {text!r}") from None
    if not values or any(not (v >= 0 and np.isfinite(v)) for v in values):
        raise argparse.ArgumentTypeError(f"round trips must be finite and >= 0, got {text!r}")
    return values


def cmd_eval(args: argparse.Namespace) -> int:
    from nima_app.eval_progress import EvalProgress
    from nima_app.evaluate import METHODS, format_table, run_eval, write_json, write_plots

    try:
        with EvalProgress(len(args.round_trips_s) * len(METHODS), max(args.jobs, 1)) as progress:
            report, series = run_eval(args.scenario, args.seed, args.round_trips_s, jobs=args.jobs, keep_series=bool(args.plots),
                                      progress=progress, noise_n=args.noise_n, jitter_s=args.jitter_s, loss=args.loss,
                                      extractor=args.extractor, tfe_model=args.tfe_model, trocar_law=args.trocar,
                                      zeroing=not args.no_zeroing, noise_draw=args.noise_draw)
    except ValueError as exc:
        print(f"nima eval: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(format_table(report))
    try:
        if args.json:
            write_json(args.json, report)
            print(f"wrote {args.json}")
        if args.plots:
            for path in write_plots(args.plots, report, series, args.scenario):
                print(f"wrote {path}")
    except OSError as exc:
        print(f"nima eval: error: cannot write output: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nima", description="NIMA teleoperation: force feedback by nonlinear impedance matching.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("identify", help="run NIMA offline on a CSV recording",
                       description="Identify and render NIMA causally on a recording: parameters used at time t come only from "
                                   "samples with time <= t - round trip / 2. INPUT needs a header with t_s,x_m,y_m,z_m,fx_n,fy_n,fz_n "
                                   "(optional held 0/1, phase label). OUTPUT gets t_s,fx_n,fy_n,fz_n,order_x,order_y,order_z. "
                                   "Bad input: one-line error, exit code 2, no output written.")
    p.add_argument("input", help="recording CSV")
    p.add_argument("-o", "--output", required=True, help="rendered-force CSV to write")
    p.add_argument("--json", help="write a summary (order histogram, nonlinear fraction, MAE, per phase) to this file")
    add_method_options(p)
    p.set_defaults(func=cmd_identify)

    p = sub.add_parser("synth", help="write a recording of the simulated nonlinear tissue",
                       description="Hunt-Crossley tissue (or the law --tissue names), scripted free / contact / hold / released "
                                   "phases, sensor noise; columns of nima identify plus held, phase and the noise-free true force.")
    p.add_argument("output", help="CSV to write")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise-n", type=non_negative, default=0.03, help="sensor noise SD per axis [N] (default 0.03)")
    p.add_argument("--rate-hz", type=positive, default=2000.0, help="sensor rate [Hz] (default 2000, the Bota SensONE's)")
    from follower.tissues import DEFAULT_TISSUE, TISSUES
    p.add_argument("--tissue", default=DEFAULT_TISSUE, metavar="LAW",
                   help=f"tissue law: {', '.join(TISSUES)} (default {DEFAULT_TISSUE}; follower/tissues.py documents each)")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("eval", help="NIMA vs IMA vs DFR in the closed-loop lab, at several round-trip delays",
                       description="Runs the scenario in the in-process lab (simulated world, operator hand, links) for NIMA, IMA "
                                   "and DFR at each round-trip delay; prints a table of errors per phase (rendered force against "
                                   "the force measured for the same motion, and against the noise-free tip force; once the "
                                   "hand lets go, against zero), peak force, nonlinear share, kick-back after release and "
                                   "stability, then the extractor's own error (the follower's tip force against the noise-free "
                                   "one, per phase and axis). Progress goes to stderr.")
    p.add_argument("--scenario", default="peg-transfer", choices=("peg-transfer",))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--round-trips-s", type=parse_round_trips, default=(0.0, 0.05, 0.3, 1.0), metavar="LIST",
                   help="round-trip delays [s], each direction of the link gets half (default 0,0.05,0.3,1.0)")
    retire_renamed(p, "--delays", "--round-trips-s", "round trips, as before")
    retire(p, "--round-trip-s", lambda value: f"nima eval takes a list of round trips: use --round-trips-s {value or 'LIST'}")
    p.add_argument("--json", help="write the results to this file")
    p.add_argument("--plots", help="write forces.png, error_histograms.png and orders.png into this folder")
    p.add_argument("--noise-n", type=non_negative, default=0.03,
                   help="sensor noise SD per axis [N] (default 0.03, a Bota SensONE-class sensor)")
    p.add_argument("--noise-draw", type=non_negative_int, default=0, metavar="K",
                   help="run the rig of --seed under another draw of the sensor's noise (default 0: the rig's own); "
                        "one draw's figures carry its luck, so compare extractors or settings on the mean of several")
    p.add_argument("--jitter-s", type=non_negative, default=0.0, help="extra delay per message, uniform in [0, J] [s] (default 0)")
    p.add_argument("--loss", type=fraction, default=0.0, help="share of messages lost on each link (default 0)")
    p.add_argument("--jobs", type=int, default=2, help="runs in parallel (default 2)")
    p.add_argument("--extractor", choices=("tfe", "nominal", "true", "true+noise"), default="tfe",
                   help="the follower's tip force: a trained extractor (default: the shipped temporal TFE, trained across "
                        "simulated rigs, or --tfe-model), nominal compensation (the tool's nominal weight and the memoryless "
                        "trocar law, which the default world's seal does not follow), "
                        "the world's true tip force (to see what extraction costs), or true+noise: the true force plus "
                        "the sensor's white noise (--noise-n), the best any extractor could do with this sensor")
    p.add_argument("--tfe-model", help="for --extractor tfe, instead of the shipped model, a file from nima train-tfe "
                                       "(one trained on one rig serves that rig: the same --seed): "
                                       "OUT.npz (the temporal TFE), OUT.thesis.npz (the thesis' network) or OUT.physics.npz "
                                       "(the physics baseline)")
    p.add_argument("--trocar", choices=("seal", "coulomb-viscous"), default="seal",
                   help="the simulated trocar's friction: the seal (LuGre, Stribeck, direction, depth and tilt; default) or "
                        "the memoryless Coulomb + viscous law that the nominal compensation writes down")
    p.add_argument("--no-zeroing", action="store_true", help="do not re-estimate the sensor offset while the tool is free")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("compare", help="offline: NIMA vs IMA, gates, motion definitions, letting go, on a synthetic recording",
                       description="Synthesises a recording, runs NIMA and IMA with both gates and both motion definitions, "
                                   "simulates letting go of the handle, prints tables and writes CSVs, summary.json and a plot into --out.")
    p.add_argument("--out", default="out/compare", help="output folder (default out/compare)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--round-trip-s", type=non_negative, default=0.0,
                   help="round-trip delay [s] (default 0); offline only the way back is delayed, by half of it")
    p.add_argument("--jobs", type=positive_int, default=2, metavar="N",
                   help="variants run in parallel, each in a process of its own (default 2; the same numbers as 1)")
    retire_one_way(p, "--delay-s", "--round-trip-s", "s")
    p.set_defaults(func=cmd_compare)

    from shared.transport import add_zenoh_arguments

    for role, helptext in (("follower", "the follower service: the simulated rig (or real devices with rig = hardware); "
                                        "identification; publishing"),
                           ("leader", "the leader service: 1 kHz haptic loop on the simulated console (or an omega.7 with "
                                      "device = omega), local rendering, motion commands")):
        p = sub.add_parser(role, help=helptext, description=helptext + ". Runs until --duration-s passes or Ctrl-C.")
        p.add_argument("--arm", help="arm name, namespaces the keys: nima/<arm>/... (default left)")
        p.add_argument("--method", choices=("nima", "ima", "dfr"), help="feedback method (default nima)")
        p.add_argument("--duration-s", type=positive, help="stop after this long (default: run until stopped)")
        p.add_argument("--config-file", help=f"a TOML file; its [{role}] table sets this service's configuration")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override one setting, dotted path and TOML value, e.g. --set identify.window_s=0.5 (repeatable)")
        p.add_argument("--record", help="write this side's force series to an .npz file at exit")
        p.add_argument("--tls-trust", metavar="NAME", action="append", default=[],
                       help=("with TLS, a certificate common name allowed to send motion commands (default: leader; "
                             "repeatable); others may watch") if role == "follower" else
                            ("with TLS, a certificate common name allowed to send models and forces (default: follower; "
                             "repeatable); others may watch"))
        p.add_argument("--session-record", metavar="FILE",
                       help="record every message sent and received and what was measured and rendered, as it happens, "
                            "to FILE (readable after a crash; see nima replay)")
        p.add_argument("--stats", help="write counters and loop statistics to this JSON file at exit")
        p.add_argument("--live", choices=("auto", "on", "off"), default="auto",
                       help="a live view of the loop's rate, the model, the force, the link and the peer, refreshed twice "
                            "a second (auto: on when stdout is a terminal, off when it is piped or redirected)")
        if role == "follower":
            p.add_argument("--seed", type=int)
            p.add_argument("--publish", choices=("fixed", "change"),
                           help="fixed: every model at 100 Hz; change: only when the leader would feel the difference "
                                "(force JND 8 %%, 0.05 N near zero, in either layer), with a 50 ms keep-alive (default change)")
        else:
            p.add_argument("--wait-follower-s", type=positive, help="how long to wait for the follower (default 20)")
        add_zenoh_arguments(p)
        p.set_defaults(func=cmd_follower if role == "follower" else cmd_leader)

    p = sub.add_parser("calibrate", help="calibrate the follower's sensor: gravity/offset model, or the frames of two sensors",
                       description="Runs the calibration manoeuvre (contact-free poses covering the workspace's orientations, "
                                   "readings at rest) on the simulated arm, fits the gravity/offset model of thesis eq. 26-31 by "
                                   "least squares, reports its residual on held-out poses and writes it for the follower "
                                   "(extractor = \"gravity\").")
    p.add_argument("what", choices=("gravity", "frames"),
                   help="gravity: the orientation-dependent gravity/offset model; frames: the rotation between the robot's "
                        "sensor and a tip-side sensor (thesis experiment 1)")
    p.add_argument("--out", help="file to write (JSON): the model, or the rotation")
    p.add_argument("--columns", type=int, choices=(5, 7), default=7, help="5: sin/cos of roll and pitch and 1; 7: plus their products (default)")
    p.add_argument("--duration-s", type=positive, default=20.0, help="length of the manoeuvre (default 20)")
    p.add_argument("--seed", type=int, default=0, help="the simulated rig")
    p.add_argument("--path-seed", type=int, default=1, help="the manoeuvre's waypoints")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("tfe-data", help="a follower's session recording as a training set for nima train-tfe --data",
                       description="Writes the sensor samples of a follower's session recording (nima follower "
                                   "--session-record FILE --set record_sensor=true: the raw reading, orientation, tip "
                                   "velocity and position and the reference tip force of every sample) as the CSV that "
                                   "nima train-tfe --data reads, one row per sample. A real rig's reference force comes "
                                   "from a sensor at the tip read beside it; the simulated rig records its own.")
    p.add_argument("session", help="the follower's session recording")
    p.add_argument("--out", required=True, help="the CSV to write")
    p.set_defaults(func=cmd_tfe_data)

    p = sub.add_parser("train-tfe", help="train the tip-force extractors (torch) and export them for the follower",
                       description="Trains the temporal TFE (the current sample, a 40 ms history and hysteresis states; "
                                   "four 3 x 64 ReLU networks averaged, one with --quick) and the thesis' TFE (7 inputs: sensor force + quaternion; 11 x 64 ReLU), and "
                                   "fits the physics baseline, each on the block split and on the thesis' per-sample random "
                                   "split, on the simulated experiment (160 000 samples, half of its segments fine manipulation: "
                                   "millimetres at a few mm/s, where the seal grips hardest) or a recording; exports them for "
                                   "numpy inference and reports each on its test split, on another path, on a path of the "
                                   "training's kind and without contact.")
    p.add_argument("--out", required=True, help="the temporal TFE's file (.npz); the thesis network and the physics baseline "
                                                "go beside it as OUT.thesis.npz and OUT.physics.npz")
    p.add_argument("--json", help="write the report to this file")
    p.add_argument("--data", help="a recording CSV (fx_robot_n,...,qw,qx,qy,qz,fx_tip_n,... and, for the temporal TFE, "
                                  "vx_m_s,... and px_m,..., one row per sensor sample) instead of the simulated experiment")
    p.add_argument("--rate-hz", type=positive, default=2000.0, help="the recording's sensor rate (default 2000)")
    p.add_argument("--quick", action="store_true", help="5 000 samples and at most 40 epochs per network (under a minute)")
    p.add_argument("--with-velocity", action="store_true",
                   help="add the tool-tip velocity to the thesis' 7 inputs: trocar friction depends on it")
    p.add_argument("--split-block", type=positive_int, default=100, metavar="N",
                   help="consecutive samples kept in the same split (default 100); the thesis' per-sample random split "
                        "is reported beside it, whose test samples lie between training samples of the same path and "
                        "so overstate accuracy")
    p.add_argument("--play-widths-um", type=positive_list, metavar="LIST",
                   help="the temporal TFE's play operators on the tip's displacement, their widths [µm] (default "
                        f"{_play_widths_um()}); on an arm, keep the smallest above the noise of its tip position")
    p.add_argument("--jobs", type=positive_int, default=None, metavar="N",
                   help="networks trained at once, one process each (default: every core this process may use, "
                        f"here {available_cpus()}); each network of an ensemble is seeded on its own, so the "
                        "models do not depend on it")
    p.add_argument("--rigs", type=parse_seeds, metavar="SEEDS",
                   help="train the temporal TFE alone (block split) across these simulated rigs (1000-1007 or 3,5,9), each "
                        "drawing its tool, seal and offset, each tared at rest first: an extractor for any simulated rig, "
                        "evaluated on the rig of --seed, which must not be one of them (how the shipped one is made)")
    p.add_argument("--seed", type=int, default=0, help="the simulated rig (and the networks' starting weights; default 0)")
    p.set_defaults(func=cmd_train_tfe)

    p = sub.add_parser("monitor", help="watch an arm's keys from a third process and log them to rerun",
                       description="Subscribes to nima/<arm>/motion, impedance and force and logs forces (measured and "
                                   "predicted), the model's order and fit, message rates and the 3-D scene to a rerun viewer "
                                   "or an .rrd file, at a reduced rate, outside both services' loops.")
    p.add_argument("--arm", default="left")
    p.add_argument("--rrd", help="write to this .rrd file instead of spawning a viewer")
    p.add_argument("--rate-hz", type=positive, default=50.0, help="logging rate (default 50)")
    p.add_argument("--duration-s", type=positive, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--stats", help="write the counters (messages received and seq numbers missing per key) to this JSON file")
    p.add_argument("--tls-trust-leader", metavar="NAME", action="append", default=[],
                   help="with TLS, a certificate common name whose motion, status and presence are a leader's "
                        "(default: leader; repeatable)")
    p.add_argument("--tls-trust-follower", metavar="NAME", action="append", default=[],
                   help="with TLS, a certificate common name whose models, forces, status and presence are a "
                        "follower's (default: follower; repeatable)")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_monitor)

    p = sub.add_parser("relay", help="a TCP relay that delays a link (latency injection without netem)",
                       description="Accepts TCP connections on --listen and relays each to --target, holding every chunk for "
                                   "half of --round-trip-ms (+ uniform jitter) in each direction, order kept. Put it between "
                                   "two zenoh peers.")
    from nima_app.relay import add_relay_arguments

    add_relay_arguments(p)
    p.set_defaults(func=lambda a: __import__("nima_app.relay", fromlist=["run_from_args"]).run_from_args(a))

    p = sub.add_parser("replay", help="summarise and plot a session recording (--session-record)",
                       description="Reads a recording written with --session-record, even one cut short by a crash, and "
                                   "prints its streams' counts, rates and gaps and the force statistics; optionally plots "
                                   "it, converts it to a rerun .rrd file, or writes the summary as JSON.")
    from nima_app.replay import add_replay_arguments, run_replay

    add_replay_arguments(p)
    p.set_defaults(func=run_replay)

    p = sub.add_parser("estop", help="emergency stop: every follower holds its arm, every leader zeroes its force",
                       description="Publishes on nima/estop. Every follower and leader that hears it latches the stop "
                                   "(the arm holds, the handle renders no force) until it is restarted. Exits 1 if no "
                                   "follower or leader was reached.")
    p.add_argument("--wait-s", type=positive, default=2.0, help="how long to wait for a listener (default 2)")
    add_zenoh_arguments(p)
    p.set_defaults(func=cmd_estop)

    p = sub.add_parser("devices", help="list the device backends: dependency present? device answering?",
                       description="One row per backend (simulated and real): whether its Python package and native "
                                   "library load, and whether the device answers. Probes move nothing: the sensor streams "
                                   "one frame, servos are pinged with torque off, the arm gets a TCP connect only. "
                                   "Exit code 0, or 1 when a device named by --bota-port, --dynamixel-port or --kinova-ip "
                                   "does not answer (or its backend's dependency is missing); 2 for a bad option.")
    p.add_argument("--bota-port", help="serial port of a Bota SensONE to try, e.g. /dev/serial/by-id/usb-BOTA_...")
    p.add_argument("--dynamixel-port", help="serial port of the instrument's servo bus to ping, e.g. /dev/ttyUSB0")
    p.add_argument("--dynamixel-baudrate", type=int, default=1_000_000, help="servo bus baud rate (default 1000000)")
    p.add_argument("--dynamixel-ids", type=_servo_ids, default=(1, 2, 3, 4), help="servo ids to ping (default 1,2,3,4)")
    p.add_argument("--kinova-ip", help="the arm's address to try (default: Kinova's factory 192.168.1.10, "
                                       "whose silence is no error)")
    p.add_argument("--json", help="also write the table to this file")
    p.set_defaults(func=cmd_devices)

    p = sub.add_parser("demo", help="follower and leader as two processes over zenoh on loopback, peg transfer",
                       description="Starts a follower and a leader service as two processes talking over zenoh on loopback, runs "
                                   "the peg-transfer task, stops both and prints message rates, rendering error per phase, the "
                                   "leader loop's period and publish-to-apply latency.")
    p.add_argument("--duration-s", type=positive, default=10.0, help="task duration (default 10, the whole peg transfer)")
    p.add_argument("--round-trip-s", type=non_negative, default=0.0,
                   help="round-trip delay through a relay between the two [s], half each way (default 0)")
    retire_one_way(p, "--delay-s", "--round-trip-s", "s")
    p.add_argument("--method", choices=("nima", "ima", "dfr"), default="nima")
    p.add_argument("--publish", choices=("fixed", "change"), default="change", help="the follower's publication mode (default change)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the summary to this file")
    p.add_argument("--arms", type=_arm_names, default=("left",), metavar="NAMES",
                   help="comma-separated arm names, e.g. left,right: a follower and a leader per arm in one zenoh network, "
                        "kept apart by the arm's name in the keys (default left)")
    p.add_argument("--out", default="out/demo", help="folder for the services' recordings, one subfolder per arm when there "
                                                     "are several (default out/demo)")
    p.set_defaults(func=cmd_demo)
    return parser


OUTPUTS = {
    # Every file or folder a command writes, as (flag, argument, is a folder, the writer makes
    # missing parent folders). Checked before the command does any work; the follower's and the
    # leader's, which their TOML configuration may also set, are checked once it is read.
    "identify": (("-o", "output", False, False), ("--json", "json", False, False)),
    "synth": (("", "output", False, False),),
    "eval": (("--json", "json", False, True), ("--plots", "plots", True, True)),
    "compare": (("--out", "out", True, True),),
    "calibrate": (("--out", "out", False, True),),
    "train-tfe": (("--out", "out", False, True), ("--json", "json", False, True)),
    "monitor": (("--rrd", "rrd", False, False), ("--stats", "stats", False, True)),
    "replay": (("--plot", "plot", False, True), ("--rrd", "rrd", False, True), ("--json", "json", False, True)),
    "devices": (("--json", "json", False, True),),
    "demo": (("--json", "json", False, True), ("--out", "out", True, True)),
}


def unwritable_output(outputs) -> str | None:
    """The first of ``(flag, path, is a folder, parents made)`` that cannot be written, in one
    line naming the flag and the path as given; None when all can."""
    from shared.files import output_problem as why

    seen: dict[Path, str] = {}
    for flag, path, folder, make_parents in outputs:
        if path is None:
            continue
        named, resolved = (f"{flag} {path}" if flag else str(path)), Path(path).resolve()
        if resolved in seen:  # the second write would replace the first
            return f"{named}: the same file as {seen[resolved]}"
        seen[resolved] = named
        reason = why(path, folder, make_parents)
        if reason:
            return f"{named}: cannot write: {reason}"
    return None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    problem = unwritable_output((flag, getattr(args, dest), folder, make_parents)
                                for flag, dest, folder, make_parents in OUTPUTS.get(args.command, ()))
    if problem:
        print(f"nima {args.command}: error: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
