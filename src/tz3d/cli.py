"""The ``tz3d`` command line."""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Callable
from pathlib import Path

from tz3d._version import __version__
from tz3d.measurements import BundleError
from tz3d.params import SiteError, load_site
from tz3d.params.models import model as model_entry
from tz3d.params.models import model_names
from tz3d.workflows.progress import Progress

SYNTH_FORMS = ("same", "independent", "timoshenko", "3d")  # workflows.synth.FORMS (not imported: start-up time)
MAX_EFFECTS = 3  # compare.diagnose.MAX_EFFECTS (not imported: start-up time)


def log(args: argparse.Namespace, msg: str) -> None:
    if not getattr(args, "quiet", False):
        print(msg, file=sys.stderr)


def load_effect_files(args: argparse.Namespace) -> None:
    """--effects PATH.py (repeatable): the user's own effect kinds, loaded before any site is read
    (and named in TZ3D_EFFECTS for the diagnosis's worker processes)."""
    from tz3d.params.contract import use_effects_files

    for name in use_effects_files(getattr(args, "effect_files", None) or []):
        log(args, f"effect kind {name!r} loaded")


def site_of(args: argparse.Namespace):
    """The command's site: --config (or the default site) with the options that set a site
    quantity applied into it, once: --solver (solid3d.linear_solver), --mesh-size
    (solid3d.mesh_size_m), --reduction (solid3d.reduction). Nothing below the command line takes them as arguments."""
    site = load_site(args.config)
    overrides = {"linear_solver": getattr(args, "solver", None), "mesh_size_m": getattr(args, "mesh_size", None),
                 "reduction": getattr(args, "reduction", None)}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return site.replace(solid3d=overrides) if overrides else site


def system_for(args: argparse.Namespace, site):
    """The assembled model the command asked for (3D: mesh from the cache or built, with progress)."""
    from tz3d.simulate import assemble

    return assemble(site, args.model, progress=lambda m: log(args, m))


def cmd_run(args: argparse.Namespace) -> int:
    from tz3d.reports.runs import likely_cause, write_passby
    from tz3d.simulate import simulate_passby
    from tz3d.solvers.newmark import PassbyDiverged

    site = site_of(args)
    system = system_for(args, site)
    bar = Progress(args.quiet, f"{args.model} pass-by")
    entry = model_entry(args.model)
    frames = args.frames if args.frames is not None else entry.passby_frames
    try:
        ds = simulate_passby(site, args.model, system=system, dt=args.dt, progress=bar, frames=frames,
                             log=lambda m: log(args, m))
    except PassbyDiverged as exc:  # a wrong answer is not delivered as a result
        raise RuntimeError(f"{exc} Nothing was written. The site's parameter furthest from the default site's: "
                           f"{likely_cause(site)}") from exc
    finally:
        bar.close()
    summary = write_passby(ds, Path(args.out), args.plots or entry.always_plots, site=site)
    for w in summary["warnings"]:
        print(f"tz3d: warning: {w}", file=sys.stderr)
    if entry.renders and not args.no_renders:
        from tz3d.reports.render3d import render_element_fields, render_frames

        log(args, "rendering p_am, q_am and the pass-by frames")
        render_element_fields(system.solid.mesh, ds, Path(args.out), names=("p_am", "q_am"))
        render_frames(system.solid.mesh, ds, Path(args.out))
    log(args, f"pass-by: {summary['steps']} steps of {summary['dt_s']:g} s, {summary['dofs']} dofs, "
              f"{summary['wall_time_s']:.2f} s -> {args.out}/result.nc")
    return 0


def cmd_receptance(args: argparse.Namespace) -> int:
    from tz3d.reports.runs import write_receptance
    from tz3d.simulate import compute_receptance

    site = site_of(args)
    if not 1 <= args.at < site.n_sleepers and not -site.n_railseats < args.at <= -1:
        raise ValueError(f"--at {args.at}: needs a sleeper with a bay beyond it: 1..{site.n_sleepers - 1} "
                         f"(ballasted) or -1..-{site.n_railseats - 1} (slab)")
    system = system_for(args, site)
    bar = Progress(args.quiet, f"{args.model} receptance", unit="freq")
    ds = compute_receptance(site, args.at, args.model, system=system, progress=bar)
    bar.close()
    summary = write_receptance(ds, Path(args.out), args.plots or model_entry(args.model).always_plots)
    log(args, f"receptance at sleeper {args.at}: peaks {summary['point_peaks_hz']} Hz -> {args.out}/result.nc")
    if "resolution" in ds.attrs:
        above = ds.frequency.values > ds.attrs["resolved_hz"]
        log(args, f"{ds.attrs['resolution']}" + (f"; {int(above.sum())} of {above.size} frequencies lie above it"
                                                  if above.any() else ""))
    return 0


def cmd_settle(args: argparse.Namespace) -> int:
    from tz3d.workflows.settle import SETTLE_PROGRESS, run_settle

    what, unit = SETTLE_PROGRESS[model_entry(args.model).settlement_law]
    bar = Progress(args.quiet, f"{args.model} {what}", unit=unit)
    summary = run_settle(site_of(args), args.model, args.traffic_mgt, Path(args.out),
                         sleepers=parse_ints(args.sleepers), at_mgt=parse_floats(args.at_mgt),
                         progress=bar, log=lambda m: log(args, m),
                         restart=args.restart, single_pass=args.single_pass, renders=not args.no_renders)
    bar.close()
    log(args, f"settlement: {summary['steps']} steps to {summary['traffic_mgt']:g} MGT -> {args.out}/result.nc")
    return 0


def parse_ints(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"expected comma-separated sleeper numbers, got {text!r}") from None


def parse_floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"expected comma-separated numbers, got {text!r}") from None


def cmd_compare(args: argparse.Namespace) -> int:
    from tz3d.workflows.compare import run_compare

    site = site_of(args)
    cmp, bd = run_compare(site, args.data, Path(args.out), history=Path(args.history) if args.history else None,
                          revision=args.revision, model=args.model)
    log(args, f"total error {cmp.total:.2f} x noise; worst channel {bd['channels'][0]['id']} "
              f"({bd['channels'][0]['normalised']:.2f}) -> {args.out}/report.html")
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    import json

    from tz3d.reports.diagnosis_report import undecided_sentence
    from tz3d.results.io import _jsonable
    from tz3d.workflows.diagnose import run_diagnose

    site = site_of(args)
    run = run_diagnose(site, args.data, Path(args.out), model=args.model,
                       kinds=tuple(args.kinds.split(",")) if args.kinds else None, scheduler=args.scheduler,
                       dt=args.dt, apply=args.apply, max_effects=args.max_effects)
    diag = run.diagnosis
    if run.site_path is not None:
        log(args, f"updated site with {run.applied} effect(s) -> {run.site_path}")
    if args.json:
        print(json.dumps(run.to_json(), default=_jsonable))
    else:
        sig = ", ".join(f.kind for f in diag.selected) or "none"
        for f in diag.hints:
            log(args, f"below significance, worth a look: {f.kind} ({f.location}), evidence {f.evidence:.2f}, "
                      f"{f.best_share[1]:.0%} of {f.best_share[0]}'s excess misfit")
        for u in diag.undecided:
            if u["undecided"]:
                log(args, f"undecided: {undecided_sentence(u)}")
        log(args, f"baseline error {diag.baseline.error:.2f}; selected: {sig} -> {args.out}/report.html")
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from tz3d.params import Effect, parse_effect
    from tz3d.workflows.synth import default_channels, synthesize

    site = site_of(args)
    effects: list[Effect] = []
    for k, (kind, sets) in enumerate(args.effects):
        table: dict = {"kind": kind}
        for item in sets:
            key, _, value = item.partition("=")
            if not _:
                raise ValueError(f"--set {item!r}: expected key=value")
            import tomllib

            try:
                table[key.strip()] = tomllib.loads(f"v = {value}")["v"]
            except tomllib.TOMLDecodeError:
                raise ValueError(f"--set {item!r}: value must be a number or a list like [5, 6]") from None
        effects.append(parse_effect(table, f"--effect #{k + 1}"))
    from tz3d.params.site import check_site

    check_site(site.with_effects(*effects), "--effect")  # sleepers outside the track, before any run
    channels = default_channels()
    if args.no_settlement:
        channels = [c for c in channels if c.kind != "settlement"]
    out = Path(args.out)
    if out.exists() and any(p.name != ".tz3d.lock" for p in out.iterdir()) and not args.force:
        raise ValueError(f"--out {out}: the folder exists and is not empty (a bundle is never overwritten; "
                         "--force replaces it)")
    out = synthesize(site, effects, out, noise=args.noise, seed=args.seed, channels=channels, form=args.form,
                     replace=args.force)
    log(args, f"bundle with {len(effects)} hidden effect(s) -> {out}")
    return 0


class EffectAction(argparse.Action):
    """--effect KIND starts an effect; following --set key=value apply to it."""

    def __call__(self, parser, ns, values, option_string=None):
        effects = getattr(ns, "effects", None) or []
        if option_string == "--effect":
            effects.append((values, []))
        else:
            if not effects:
                parser.error("--set must follow an --effect")
            effects[-1][1].append(values)
        ns.effects = effects


def cmd_history(args: argparse.Namespace) -> int:
    from tz3d.reports.compare_report import plot_history

    folder = Path(args.history)
    if not (folder / "history.json").exists():
        raise ValueError(f"{folder}: no history.json (run tz3d compare first)")
    out = plot_history(folder, Path(args.out) if args.out else folder / "history.png")
    log(args, f"history plot -> {out}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from tz3d.workflows.compare import calibrate

    site = site_of(args)
    if model_entry(args.model).calibration == "exact_gradient":
        from tz3d.workflows.compare import calibrate_3d_to

        if args.band is not None and args.band[0] >= args.band[1]:
            raise ValueError(f"--band {args.band[0]:g} {args.band[1]:g}: the lower edge must lie below the upper")
        summary = calibrate_3d_to(site, args.data, Path(args.out), max_iterations=args.iterations,
                                  progress=None if args.quiet else print,
                                  band=None if args.band is None else tuple(args.band))
        log(args, f"3D receptance error {summary['objective_before']:.3g} -> {summary['objective_after']:.3g} in "
                  f"{summary['iterations']} iterations ({summary['factorisations']} factorisations, "
                  f"{summary['wall_time_s']:.0f} s) -> {args.out}/calibrated_site.toml")
        for name, (lo, hi) in summary["intervals"].items():
            flag = "  NOT PINNED by these data" if name in summary["not_pinned"] else ""
            log(args, f"  {name} = {summary['parameters'][name]:.4g} (95 %: {lo:.4g} - {hi:.4g}){flag}")
        if (untied := summary.get("layer_order_untied")) is not None:
            for inv in untied["layer_order_inverted"]:
                log(args, f"  layer order kept: the first fit had {inv['lower']} ({inv['lower_pa'] / 1e6:.0f} MPa) softer "
                          f"than {inv['upper']} ({inv['upper_pa'] / 1e6:.0f} MPa), which the data do not demand (the "
                          f"intervals overlap); fitted again with the two tied (Phi {untied['objective_after']:.3g} "
                          f"untied, {summary['objective_after']:.3g} tied)")
        for inv in summary["layer_order_inverted"]:
            log(args, f"  warning: {inv['lower']} ({inv['lower_pa'] / 1e6:.0f} MPa) came out softer than {inv['upper']} "
                      f"above it ({inv['upper_pa'] / 1e6:.0f} MPa), against the source's order; "
                      + ("the data demand it (the intervals do not overlap)" if inv["demanded_by_data"] else
                         "the data do not demand it (the intervals overlap) even with the layers above tied"))
        return 0
    _new, summary = calibrate(site, args.data, Path(args.out), max_evaluations=args.max_evaluations,
                              only=None if args.only is None else tuple(args.only))
    log(args, f"receptance error {summary['objective_before']:.3g} -> {summary['objective_after']:.3g} in "
              f"{summary['evaluations']} runs -> {args.out}/calibrated_site.toml")
    return 0


def cmd_mesh(args: argparse.Namespace) -> int:
    from tz3d.reports.runs3d import write_mesh

    site = site_of(args)
    summary = write_mesh(site, Path(args.out), log=lambda m: log(args, m))
    log(args, f"mesh: {summary['nodes']} nodes, {summary['hexahedra']} hexahedra, {summary['dofs']} dofs "
              f"-> {args.out}/summary.json")
    return 0


def cmd_static(args: argparse.Namespace) -> int:
    from tz3d.reports.runs3d import write_static
    from tz3d.simulate import compute_static

    site = site_of(args)
    system = system_for(args, site)
    log(args, f"static gravity state, {system.n_dof} dofs ({system.backend})")
    ds = compute_static(site, args.model, system=system)
    summary = write_static(system, ds, Path(args.out), renders=not args.no_renders)
    log(args, f"static: max sleeper displacement {summary['max_static_sleeper_displacement_m'] * 1e3:.3f} mm "
              f"in {summary['wall_time_s']:.1f} s -> {args.out}/result.nc")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from tz3d.workflows.demo import run_demo

    run_demo(site_of(args), Path(args.out), quiet=args.quiet)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from tz3d.workflows.bench import BenchSettings, run_benchmark

    site = site_of(args)
    settings = BenchSettings(dt_3d=args.dt, receptance_points_3d=args.receptance_points,
                             traffic_mgt=args.traffic_mgt)
    bar = Progress(args.quiet, "3d pass-by")
    r = run_benchmark(site, Path(args.out), settings, log=lambda m: log(args, m), progress=bar)
    bar.close()
    log(args, f"benchmark: 3D {r['dofs']['3d']} dofs, pass-by {r['timings_s']['3d_passby']:.0f} s "
              f"({r['passby_time_ratio']:.0f}x the 2D) -> {args.out}/report.md")
    return 0


def cmd_effects(args: argparse.Namespace) -> int:
    from tz3d.effects import describe_effects

    print(describe_effects())
    return 0


def cmd_site(args: argparse.Namespace) -> int:
    from tz3d.params import save_site

    site = site_of(args)
    if args.write:
        save_site(site, args.write)
        log(args, f"site written to {args.write}")
    else:
        import tomli_w

        print(tomli_w.dumps(site.to_dict()))
    return 0


def effects_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--effects", action="append", dest="effect_files", metavar="PATH.py",
                   help="a Python file of your own effect kinds (repeatable; docs/effects.md, 'Adding an effect')")


def common(p: argparse.ArgumentParser, model: bool = True, out: bool = True, data: bool = False) -> None:
    p.add_argument("--config", help="site TOML file (default: the built-in default site)")
    effects_option(p)
    if data:
        p.add_argument("--data", required=True, help="measurement bundle folder")
    if model:
        p.add_argument("--model", default="2d", choices=model_names(), help="model to run")
        mesh_size_option(p)
        p.add_argument("--solver", choices=["auto", "pardiso", "superlu", "amg", "petsc"], default=None,
                       help="3D linear solver (default: the site's solid3d.linear_solver); petsc runs under "
                            "mpiexec -n N (README, Running on more cores)")
    if out:
        p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def declared(section: str, key: str, kind: type = float):
    """An argparse type for an option that sets a site quantity: parsed as ``kind`` and checked
    against that quantity's declared range (params/), so the option and the site file refuse the
    same values with the same range in the message (argparse makes it a usage error, exit 2)."""
    import dataclasses

    from tz3d.params.fields import SiteError, check_value, describe_range
    from tz3d.params.site import Site

    meta = {f.name: f.metadata for f in dataclasses.fields(getattr(Site(), section))}[key]
    unit = meta.get("unit", "")

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        try:
            check_value(value, meta, f"{section}.{key}")
        except SiteError:
            raise argparse.ArgumentTypeError(f"{text}{' ' + unit if unit not in ('', '-') else ''} is outside the "
                                             f"allowed range {describe_range(meta)} of {section}.{key}") from None
        return value
    parse.__name__ = key  # argparse names the type in its messages
    return parse


def declared_choices(section: str, key: str) -> tuple[str, ...]:
    """The choices a site key declares (params/), for the option that sets it."""
    import dataclasses

    from tz3d.params.site import Site

    return {f.name: f.metadata for f in dataclasses.fields(getattr(Site(), section))}[key]["choices"]


def bounded(kind: type, low: float, high: float, unit: str = "", name: str = "") -> Callable[[str], float]:
    """An argparse type: ``kind`` within [low, high] (nan refused), the range in the message."""
    shown = f"{low:g} to {high:g}" if kind is int else f"[{low:g}, {high:g}]"
    suffix = f" {unit}" if unit else ""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{text}{suffix} is outside the allowed range {shown}{suffix}"
                                             f"{' of ' + name if name else ''}")
        return value
    return parse


iteration_count = bounded(int, 1, 10_000)  # --iterations, --max-evaluations
noise_level = bounded(float, 0.0, 0.5)  # --noise: a fraction of each channel's range
max_effects_count = bounded(int, 1, MAX_EFFECTS, name="--max-effects")
band_hz = bounded(float, 0.1, 5000.0, "Hz", "--band")  # --band: the fitted frequencies


def mesh_size_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mesh-size", type=declared("solid3d", "mesh_size_m"), default=None, metavar="H",
                   help="3D model: target element edge along the track [m] (default: solid3d.mesh_size_m, "
                        "the mesh make demo uses)")
    p.add_argument("--reduction", choices=declared_choices("solid3d", "reduction"), default=None,
                   help="3D pass-bys: none (the full model) or constraint_modes (the reduced-order model that keeps "
                        "the rail and every contact exact; default: solid3d.reduction)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tz3d", description="Railway transition zones: simulate, "
                                     "predict settlement, compare with measurements.")
    sub = parser.add_subparsers(dest="command", required=True)
    commands: dict[str, Callable[[argparse.Namespace], int]] = {}

    p = sub.add_parser("run", help="one pass-by of the two bogies")
    common(p)
    p.add_argument("--dt", type=declared("analysis", "time_step_s"), default=None, help="time step [s] (default: the site's)")
    p.add_argument("--plots", action="store_true", help="write PNG plots next to the results")
    p.add_argument("--frames", type=int, default=None, help="3D: pass-by snapshots to render (default 6)")
    p.add_argument("--no-renders", action="store_true", help="3D: skip the PNG renders")
    commands["run"] = cmd_run

    p = sub.add_parser("receptance", help="rail receptance of the unloaded track")
    common(p)
    p.add_argument("--at", type=int, required=True, help="sleeper / rail seat number")
    p.add_argument("--plots", action="store_true")
    commands["receptance"] = cmd_receptance

    p = sub.add_parser("settle", help="long-term differential settlement (checkpointed, resumable)")
    common(p)
    p.add_argument("--traffic-mgt", type=float, required=True, help="accumulated traffic to reach [MGT]")
    p.add_argument("--restart", action="store_true", help="discard an existing run in --out")
    p.add_argument("--sleepers", default="5,11", help="sleepers for the settlement-versus-traffic plot")
    p.add_argument("--at-mgt", default="1,4,8,12", help="traffic points for the longitudinal-level plot")
    p.add_argument("--no-renders", action="store_true", help="3D: skip the PNG renders")
    p.add_argument("--single-pass", action="store_true",
                   help="3D: Eqs. 14-15 from one pass-by of the virgin track (the source's estimate) instead of "
                        "the iterative loop of its Fig. 4")
    commands["settle"] = cmd_settle

    p = sub.add_parser("mesh", help="build (or fetch from meshes/) the 3D transition mesh; statistics and a render")
    common(p, model=False)
    mesh_size_option(p)
    commands["mesh"] = cmd_mesh

    p = sub.add_parser("static", help="gravity state: displacements (and p, q stresses in 3D) with renders")
    common(p)
    p.add_argument("--no-renders", action="store_true", help="3D: skip the PNG renders")
    commands["static"] = cmd_static

    p = sub.add_parser("demo", help="the main job: pass-by, receptances, settlement and report")
    common(p, model=False)
    commands["demo"] = cmd_demo

    p = sub.add_parser("bench", help="2D versus 3D on one site: receptances, pass-by, settlement, cost (report)")
    common(p, model=False)
    mesh_size_option(p)
    p.add_argument("--dt", type=declared("solid3d", "time_step_s"), default=None,
                   help="3D pass-by time step [s] (default solid3d.time_step_s)")
    p.add_argument("--receptance-points", type=declared("solid3d", "receptance_points", int), default=None,
                   help="3D receptance frequencies per point (default: solid3d.receptance_points)")
    p.add_argument("--traffic-mgt", type=float, default=12.0, help="traffic for the settlement comparison [MGT]")
    commands["bench"] = cmd_bench

    p = sub.add_parser("compare", help="compare the model with a measurement bundle")
    common(p, data=True)
    p.add_argument("--history", help="history folder (default: the parent of --out)")
    p.add_argument("--revision", help="name of this model revision in the history (default: site name)")
    commands["compare"] = cmd_compare

    p = sub.add_parser("diagnose", help="find which physical effect the model is missing")
    common(p, model=False, data=True)
    p.add_argument("--model", default="2d", choices=model_names(),
                   help="3d: the 2D diagnosis's best candidates refitted in the 3D model (its error before and after)")
    mesh_size_option(p)
    p.add_argument("--json", action="store_true", help="print the ranking as one JSON object on stdout")
    p.add_argument("--apply", action="store_true", help="write DIR/site.toml with the significant effects")
    p.add_argument("--kinds", help="comma-separated subset of effect kinds")
    p.add_argument("--scheduler", help="Dask scheduler address (default: a local cluster)")
    p.add_argument("--dt", type=declared("analysis", "time_step_s"), default=None,
                   help="pass-by time step of the fits [s] (default 0.002; 0.004 is twice as fast and coarser)")
    p.add_argument("--max-effects", type=max_effects_count, default=MAX_EFFECTS,
                   help=f"stop after this many significant effects, 1..{MAX_EFFECTS} (default {MAX_EFFECTS}; 1 skips "
                        "the search for a second effect)")
    commands["diagnose"] = cmd_diagnose

    p = sub.add_parser("synth", help="synthetic bundle with hidden effects and realistic noise")
    common(p, model=False)
    p.add_argument("--effect", action=EffectAction, dest="effects", default=[], help="effect kind to hide")
    p.add_argument("--set", action=EffectAction, dest="effects", help="key=value for the last --effect")
    p.add_argument("--noise", type=noise_level, default=0.03,
                   help="noise level: fraction of each channel's range, in [0, 0.5] (default 0.03)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--form", choices=SYNTH_FORMS, default="same",
                   help="generating model: tz3d's own 2D model with white noise, one that differs in form "
                        "(finer rail, clamped ends, Rayleigh damping, unfitted parameters +-10 %%, non-white noise), "
                        "'timoshenko': that one with a Timoshenko rail and a continuous top slab, "
                        "or the 3D model (solid3d.mesh_size_m) with that noise")
    p.add_argument("--force", action="store_true", help="replace an existing bundle folder")
    p.add_argument("--no-settlement", action="store_true", help="leave out the settlement channels (fast)")
    commands["synth"] = cmd_synth

    p = sub.add_parser("history", help="plot the error over the model revisions")
    p.add_argument("--history", required=True, help="folder holding history.json")
    p.add_argument("--out", help="PNG file (default: HISTORY/history.png)")
    p.add_argument("--quiet", action="store_true")
    commands["history"] = cmd_history

    p = sub.add_parser("calibrate", help="calibration on the receptances (source Sec. 4): Nelder-Mead for the 2D "
                                         "model, bounded least squares with exact gradients for the 3D model")
    common(p, model=True, data=True)
    p.add_argument("--max-evaluations", type=iteration_count, default=400, help="2D: Nelder-Mead model runs")
    p.add_argument("--iterations", type=iteration_count, default=12, help="3D: least-squares iterations (each a sweep of "
                                                               "30 frequencies per channel and its gradient)")
    p.add_argument("--band", type=band_hz, nargs=2, default=None, metavar=("LO", "HI"),
                   help="3D: the fitted band [Hz], from 0.1 to 5000 (default: from 20 Hz up to what the mesh resolves, "
                        "at most 500; a band given is fitted as given, beyond the mesh if it says so; data from a "
                        "model may start lower)")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME",
                   help="2D: fit only these parameters (section.key, e.g. slab.rail_pad_stiffness_n_per_m) or "
                        "sections (ballasted, slab); the others keep the site's values")
    commands["calibrate"] = cmd_calibrate

    p = sub.add_parser("effects", help="list the physical effects (tz-effects/1)")
    effects_option(p)
    commands["effects"] = cmd_effects

    p = sub.add_parser("site", help="print or write the (default) site file")
    common(p, model=False, out=False)
    p.add_argument("--write", help="write the site TOML to this file")
    commands["site"] = cmd_site

    parser.set_defaults(_commands=commands)
    return parser


def configure_logging(quiet: bool) -> None:
    """Progress messages of the library ('tz3d' logger, INFO) on stderr, silent with --quiet."""
    import logging

    logger = logging.getLogger("tz3d")
    logger.setLevel(logging.WARNING if quiet else logging.INFO)
    if not any(getattr(h, "tz3d_cli", False) for h in logger.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        handler.tz3d_cli = True
        logger.addHandler(handler)


FOLDER_COMMANDS = ("run", "receptance", "settle", "mesh", "static", "demo", "bench", "compare", "diagnose",
                   "synth", "calibrate")  # commands whose --out is a folder


@contextlib.contextmanager
def output_folder(args: argparse.Namespace):
    """Check --out before any computation and hold an advisory lock on it while the command
    runs: a file, a folder inside a measurement bundle (except for synth, which writes one) or
    an unwritable place is refused; a second tz3d run into the same folder is refused while the
    first holds it. A folder this creates and leaves empty (a command that failed on its input)
    is removed again."""
    if args.command not in FOLDER_COMMANDS or not getattr(args, "out", None):
        yield
        return
    import fcntl
    import os

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, not a folder")
    inside = [p for p in (out.resolve(), *out.resolve().parents) if (p / "bundle.toml").is_file()]
    if inside and not (args.command == "synth" and inside[0] == out.resolve()):
        raise ValueError(f"--out {out}: lies inside the measurement bundle {inside[0]} (bundles are never written to)")
    existing = next(p for p in (out.resolve(), *out.resolve().parents) if p.exists())
    if not os.access(existing, os.W_OK):
        raise ValueError(f"--out {out}: {existing} is not writable")
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    lock_path = out / ".tz3d.lock"
    with lock_path.open("a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ValueError(f"--out {out}: another tz3d run is writing into this folder") from None
        try:
            yield
        finally:
            lock_path.unlink(missing_ok=True)
            if created and not any(out.iterdir()):
                out.rmdir()


def main(argv: list[str] | None = None) -> int:
    from tz3d.solvers import mpi

    if not mpi.lead():  # under mpiexec the other ranks served rank 0's solves until it finished
        return 0
    parser = build_parser()
    parser.add_argument("--version", action="version", version=f"tz3d {__version__}")
    args = parser.parse_args(argv)
    configure_logging(quiet=getattr(args, "quiet", False))
    try:
        with output_folder(args):
            load_effect_files(args)
            return args._commands[args.command](args)
    except (SiteError, BundleError, ValueError, RuntimeError) as exc:
        if getattr(args, "debug", False):
            raise
        print(f"tz3d: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tz3d: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. tz3d effects | head
        sys.stderr.close()
        return 0
    except Exception as exc:  # noqa: BLE001 - the last line of defence: one line, not a traceback
        if getattr(args, "debug", False):
            raise
        print(f"tz3d: unexpected error ({type(exc).__name__}): {exc}; run again with --debug for the traceback",
              file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
