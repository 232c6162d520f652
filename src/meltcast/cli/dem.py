"""``meltcast pack`` (one DEM packing run) and ``meltcast clump`` (a clump template for a shape)."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

from meltcast import validation as V
from meltcast.errors import MeltcastError

from meltcast.cli.common import _add_materials_arg, _count, _fraction, _materials, _positive

#: Seconds >= 0 (0: a checkpoint between every two kernel runs of the protocol).
_seconds = V.argtype(V.Interval(0, None), float, "a number of seconds")
_non_negative = V.argtype(V.Interval(0, None), float, "a number")
_positive_le1 = V.argtype(V.Interval(0, 1, closed="right"), float, "a number")


def _reads(text: str) -> tuple:
    """``10,500,1250``: increasing whole numbers of taps."""
    vals = tuple(_count(t.strip()) for t in text.split(","))
    if list(vals) != sorted(set(vals)):
        raise argparse.ArgumentTypeError(f"{text} must be increasing tap counts")
    return vals


def _surface_energy(text: str):
    """``0.05`` or one value per class, ``0.05,0.05,0.08`` (J/m^2, each >= 0)."""
    vals = tuple(_non_negative(t.strip()) for t in text.split(","))
    return vals[0] if len(vals) == 1 else vals


def _warn(lines) -> None:
    """What the user should know beside a result: one ``meltcast: warning:`` line each (stderr,
    so that ``--json`` output stays clean)."""
    for w in lines:
        print(f"meltcast: warning: {w}", file=sys.stderr)


def _note_checkpoint(a, info: dict) -> None:
    """One stderr line when a run continued from its checkpoint (none for a fresh run)."""
    if a.quiet or not info or info.get("resumed_step") is None:
        return
    if info.get("was_done"):
        what = "the run had finished: its result, from the checkpoint (delete the file to run again)"
    else:
        what = f"resumed at step {info['resumed_step']:,}"
    print(f"meltcast: checkpoint {info['path']!r}: {what}", file=sys.stderr)


def _run_pack(a) -> int:
    from meltcast.dem.pack import check_save_path, pack

    if a.save:
        check_save_path(a.save)  # refuse before a possibly long run, not after it
    if a.resume_any_code and not a.checkpoint:
        raise MeltcastError("--resume-any-code resumes a --checkpoint FILE; none was given")
    if a.peek and not a.checkpoint:
        raise MeltcastError("--peek reads a --checkpoint FILE; none was given")
    if a.peek and a.save:
        raise MeltcastError("--peek does not save particles (--save): it only measures the checkpoint's state")
    blend, density, gamma, notes = a.blend, None, a.surface_energy, []
    if a.materials is not None:
        from meltcast.materials import Blend

        mat = _materials(a)
        if a.blend is None:
            raise MeltcastError("--materials applies to --blend (its classes' size distributions), not --mono")
        blend = Blend.parse(a.blend, mat.classes)
        rho = sorted({c.density for c in mat.classes})
        density = blend.density
        if len(rho) > 1:
            notes.append(f"the DEM gives every sphere one density: {density:.0f} kg/m^3, the blend's mean (the "
                         f"classes range {rho[0]:g}-{rho[-1]:g}); the volume fractions use each class's own")
        if gamma is None and a.bond_number is None and any(c.surface_energy for c in mat.classes):
            gamma = tuple(float(c.surface_energy or 0.0) for c in mat.classes)  # the file's, per class
    try:
        res = pack(mono_mm=a.mono, blend=blend, n_particles=a.n_particles, friction=a.friction,
                   restitution=a.restitution, rolling_friction=a.rolling_friction,
                   youngs_modulus=a.youngs_modulus, law=a.law, protocol=a.protocol,
                   container=a.container, container_diameter_mm=a.container_diameter,
                   lateral_mm=a.lateral, seed=a.seed, dt_scale=a.dt_scale, max_steps=a.max_steps,
                   mass_scaling=a.mass_scaling,
                   span=a.span, d_min_um=a.d_min, shape=a.shape, clump_rho=a.rho, clump_theta=a.theta,
                   clump_max_spheres=a.max_spheres, surface_energy=gamma, density=density,
                   bond_number=a.bond_number, size_exponent=a.size_exponent, tap_mode=a.tap_mode,
                   tap_height_mm=a.tap_height, tap_rate=a.tap_rate, tap_reads=a.tap_reads, tap_tol=a.tap_tol,
                   max_taps=a.max_taps, tap_intensity=a.tap_intensity, cylinder_mm=a.cylinder, threads=a.threads,
                   quiet=a.quiet or a.json,
                   checkpoint=a.checkpoint, checkpoint_every=a.checkpoint_every,
                   resume_any_code=a.resume_any_code, peek=a.peek)
    except KeyboardInterrupt:
        if a.checkpoint and not a.quiet and os.path.isfile(a.checkpoint):  # none before the first write
            print(f"meltcast: checkpoint {a.checkpoint!r} holds the run so far; the same command resumes it",
                  file=sys.stderr)
        raise
    if a.save:
        res.save(a.save)
    pk_info = res.settings.get("peek")
    if pk_info:
        last = pk_info.get("last_reading") or {}
        if pk_info["finished"]:
            what = "the run had finished"
        else:
            what = f"unfinished at t = {pk_info['t']:.4g} s, step {pk_info['steps']:,}"
            reading = ", ".join(f"{k} {v:.3g}" for k, v in last.items() if k != "t" and isinstance(v, (int, float)))
            if "ke_ratio" in last:
                reading += f"; the stop rule wants ke_ratio < {res.settings.get('ke_ratio'):g}"
            if reading:
                what += f" ({reading})"
            what += ": a provisional figure"
        print(f"meltcast: peek at checkpoint {a.checkpoint!r} (written {pk_info.get('written')}): {what}",
              file=sys.stderr)
    else:
        _note_checkpoint(a, res.checkpoint)
    _warn(notes + list(res.warnings))
    if a.json:
        print(json.dumps(res.to_dict(), indent=2, default=float))
        return 0
    print(f"{res.protocol}: {res.n_particles} particles, {res.n_steps} steps of {res.dt:.3g} s "
          f"in {res.wall_s:.1f} s ({res.psteps_per_s:,.0f} particle-steps/s)")
    if math.isfinite(res.phi_core):
        print(f"  phi_core = {res.phi_core:.4f}   phi_bulk = {res.phi_bulk:.4f}")
        wc = res.settings.get("wall_correction")
        if wc:
            print(f"  in a {wc['cylinder_mm']:g} mm cylinder (wall correction x{wc['factor']:.4f}): "
                  f"{wc['phi_cylinder']:.4f}")
    else:
        print(f"  phi_core: none (no core region, see the warning)   phi_bulk = {res.phi_bulk:.4f}")
    if res.protocol == "tap":
        curve = res.tap_curve
        print(f"  {res.n_taps} taps (stopping tap); phi_bulk {curve[0]['phi_bulk']:.4f} poured -> "
              f"{curve[-1]['phi_bulk']:.4f} tapped")
    if a.save:
        print(f"  saved {a.save}")
    return 0


def _run_clump(a) -> int:
    from meltcast.dem.pack import clump_template, repair_warning
    from meltcast.paths import writable_file

    if a.save:
        writable_file(a.save, "clump template")  # refuse before the work, not after it
    t = clump_template(a.shape, rho=a.rho, theta=a.theta, max_spheres=a.max_spheres, method=a.method)
    if a.save:
        t.save(a.save)
    warnings = [w for w in [repair_warning(a.shape, t.metrics.get("repairs"))] if w]
    _warn(warnings)
    out = {"shape": a.shape, "method": a.method, "rho": a.rho, "theta": a.theta,
           "max_spheres": a.max_spheres, "n_spheres": t.n_spheres, **t.metrics,
           "centres": t.centres.tolist(), "radii": t.radii.tolist(), "d_eq": t.d_eq, "warnings": warnings}
    if a.json:
        print(json.dumps(out, indent=2, default=float))
        return 0
    m = t.metrics
    print(f"{a.shape}: {t.n_spheres} spheres (rho {a.rho:g}, theta {a.theta:g} deg, {a.method})")
    print(f"  volume ratio {m.get('volume_ratio', float('nan')):.4f}   RMS deviation "
          f"{m.get('rms_deviation', float('nan')):.4f} d_eq   Hausdorff {m.get('hausdorff', float('nan')):.4f} d_eq")
    if a.save:
        print(f"  saved {a.save}")
    return 0


def register(sub) -> dict:
    """``pack`` and ``clump``."""
    pk = sub.add_parser("pack", help="one DEM packing run (spheres)")
    src = pk.add_mutually_exclusive_group(required=True)
    src.add_argument("--mono", type=_fraction, metavar="D_MM", help="monodisperse spheres of this diameter, mm")
    src.add_argument("--blend", help="S-3:S-2:S-1 blend drawn from the HMX size distributions (or, with "
                                     "--materials, from that file's classes in its order)")
    _add_materials_arg(pk)
    pk.add_argument("--n-particles", type=int, default=2000)
    pk.add_argument("--friction", type=_fraction, default=0.5)
    pk.add_argument("--restitution", type=_fraction, default=0.5)
    pk.add_argument("--rolling-friction", type=_fraction, default=0.0)
    pk.add_argument("--youngs-modulus", type=_fraction, default=5e6, help="Pa (default 5e6, softened)")
    pk.add_argument("--law", default="hertz", choices=V.CONTACT_LAWS)
    adh = pk.add_mutually_exclusive_group()
    adh.add_argument("--surface-energy", type=_surface_energy, default=None, metavar="J_PER_M2",
                     help="adhesion: surface energy, J/m^2 (one value, or one per class: 0.05,0.05,0.08)")
    adh.add_argument("--bond-number", type=_non_negative, default=None, metavar="B",
                     help="adhesion: Bond number (pull-off over weight) at the finest class's median "
                          "true size (or the --mono size)")
    pk.add_argument("--size-exponent", type=_positive_le1, default=1.0, metavar="C",
                    help="the blend's sizes are true sizes compressed by C (campaign scenes): adhesion "
                         "keeps each sphere's true Bond number (default 1: true sizes)")
    pk.add_argument("--protocol", default="pour", choices=V.PROTOCOLS)
    tp = pk.add_argument_group("tap protocol (defaults: USP <616> Method I)")
    tp.add_argument("--tap-mode", default="drop", choices=V.TAP_MODES,
                    help="drop: fall --tap-height onto an anvil (default); shake: one vibration cycle")
    tp.add_argument("--tap-height", type=_positive, default=3.0, metavar="MM", help="drop height, mm (default 3)")
    tp.add_argument("--tap-rate", type=_positive, default=250.0, metavar="PER_MIN",
                    help="taps per minute (default 250): a tap settles for at most one period")
    tp.add_argument("--tap-reads", type=_reads, default=(10, 500, 1250, 2500), metavar="N,N,...",
                    help="taps after which the volume is read (default 10,500,1250,2500, then every 1250)")
    tp.add_argument("--tap-tol", type=_non_negative, default=0.02,
                    help="stop when two reads differ by less than this fraction of the volume (default 0.02)")
    tp.add_argument("--max-taps", type=_count, default=10_000)
    tp.add_argument("--tap-intensity", type=_positive, default=2.0, metavar="G",
                    help="shake: peak acceleration in g (default 2)")
    tp.add_argument("--cylinder", type=_positive, default=50.0, metavar="D_MM",
                    help="measuring cylinder of the wall correction (default 50 mm, the study's)")
    pk.add_argument("--container", default="periodic", choices=V.CONTAINERS)
    pk.add_argument("--container-diameter", type=_fraction, default=None, metavar="D_MM",
                    help="cylinder diameter, mm (default automatic)")
    pk.add_argument("--lateral", type=_fraction, default=None, metavar="L_MM",
                    help="lateral size of a periodic or box container, mm (default automatic)")
    pk.add_argument("--shape", default=None,
                    help="particle shape: sphere (default), ellipsoid:A:B:C, polyhedron, cube, a mesh "
                         "file, or 'classes' for each HMX class's own shape; non-spheres are clumps")
    pk.add_argument("--rho", type=_fraction, default=0.3, help="clumps: smallest/largest sphere radius")
    pk.add_argument("--theta", type=_fraction, default=160.0, help="clumps: largest intersection angle, deg")
    pk.add_argument("--max-spheres", type=int, default=None, help="clumps: cap on spheres per clump")
    pk.add_argument("--span", type=_fraction, default=2.5,
                    help="truncate each class's PSD at +-SPAN sigma (recorded; default 2.5)")
    pk.add_argument("--d-min", type=_fraction, default=None, metavar="UM",
                    help="also drop particles finer than this diameter, um (recorded)")
    pk.add_argument("--seed", type=int, default=0)
    pk.add_argument("--dt-scale", type=_fraction, default=1.0)
    pk.add_argument("--max-steps", type=int, default=5_000_000)
    pk.add_argument("--mass-scaling", action=argparse.BooleanOptionalAction, default=True,
                    help="compress: minimise with each particle's mass times (largest radius / its radius)^2, "
                         "so the step grows by the size ratio (a frictionless jammed state is an energy minimum, "
                         "which masses do not move; default on)")
    pk.add_argument("--threads", type=int, default=None,
                    help="Numba threads (default 1: safe on a busy machine; results are the same for any count)")
    pk.add_argument("--save", default=None, metavar="FILE", help="write particles (.npz, .vtk or .xyz)")
    pk.add_argument("--checkpoint", default=None, metavar="FILE",
                    help="keep the run's whole state in FILE (.npz), written atomically every "
                         "--checkpoint-every seconds, on Ctrl-C and at the end; the same command rerun "
                         "resumes from it and gives the uninterrupted run's result bit for bit. Once the "
                         "run has finished, rerunning prints its result from FILE without stepping "
                         "(delete FILE to run afresh). A FILE of other settings (--threads aside) or "
                         "other code is refused")
    # 300 s is meltcast.dem.checkpoint.DEFAULT_EVERY_S (not imported: the parser stays free of numpy)
    pk.add_argument("--checkpoint-every", type=_seconds, default=300.0, metavar="SECONDS",
                    help="wall time between checkpoints, s (default 300)")
    pk.add_argument("--resume-any-code", action="store_true",
                    help="resume a --checkpoint that other DEM sources wrote (not bit-identical to an "
                         "uninterrupted run; the JSON result's settings.code_lineage lists the codes)")
    pk.add_argument("--peek", action="store_true",
                    help="measure the state that --checkpoint FILE holds now, without stepping or writing it "
                         "(a long run may be going on in another process): a provisional result, said so "
                         "in one line and in the JSON's settings.peek")
    pk.add_argument("--json", action="store_true")
    pk.add_argument("--quiet", action="store_true")
    pc = sub.add_parser("clump", help="build a clump template of overlapping spheres for a shape")
    pc.add_argument("--shape", required=True, help="ellipsoid:A:B:C, polyhedron, cube, sphere, or a mesh file")
    pc.add_argument("--rho", type=_fraction, default=0.3)
    pc.add_argument("--theta", type=_fraction, default=160.0)
    pc.add_argument("--max-spheres", type=int, default=None)
    pc.add_argument("--method", default="medial", choices=V.CLUMP_METHODS)
    pc.add_argument("--save", default=None, metavar="FILE.json")
    pc.add_argument("--json", action="store_true")
    return {"pack": _run_pack, "clump": _run_clump}
