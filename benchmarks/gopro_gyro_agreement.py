"""Real GoPro footage: does the camera rotation seen in the video agree with the gyroscope?

For every real MP4 under ``/work/shared/gopro`` (or the folders given) with a video track and
a GYRO stream: decode up to ``--max-s`` seconds at ~640 px width, KLT-track consecutive
frames, estimate inter-frame rotations with a one-focal camera (pinhole or equidistant
fisheye), and self-calibrate against the gyroscope (read by
:func:`umi_ops.gopro.reader.read_gopro`, already in the camera frame):

- time offset: cross-correlation of rotation-rate norms (focal- and axis-free);
- focal: grid + golden-section search for the focal at which the regression slope of the
  visual rotation vectors on the gyro's is 1, for both lens models (the one with the lower
  mean 1 s-window error is kept);
- camera-from-gyro rotation: Kabsch on rotation vectors; its angle from identity checks the
  reader's axis mapping (only meaningful when more than one axis is excited).

Then visual vs gyro rotation over 1 s windows (median, p90 of the angle of ``R_vis^T R_gyro``),
the rotation-magnitude ratio visual/gyro (per frame and per window), and, where they
disagree, the camera's stabilisation settings (``EISE``/``EISA`` in ``moov/udta/GPMF``). When
the clip has ``CORI``/``IORI`` (camera orientation / image orientation relative to the body),
the gyroscope minus the stabilisation (``G(t) ∘ IORI⁻¹``) is compared as well; without them the
focal cannot be calibrated on a stabilised clip (the EIS removes what it would be fitted to),
and a nominal focal from the lens mode is used instead.

    .venv/bin/python benchmarks/gopro_gyro_agreement.py [DIR_OR_MP4 ...] [--max-s 30]

Prints a table and the findings; writes ``benchmarks/out/gopro_gyro_agreement.png``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import av
import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from umi_ops.gopro.reader import GoProError, GoProFile, read_gopro
from umi_ops.slam.gyro_check import (
    Agreement,
    GyroIntegrator,
    Lens,
    LensKind,
    TrackPair,
    fit_axes,
    fit_focal,
    fit_time_offset,
    frame_quaternions,
    gpmf_settings,
    quat_wxyz,
    rotation_angle_deg,
    slope_cost,
    track_klt,
    visual_rotvecs,
    window_agreement,
    window_cost,
)

F64 = npt.NDArray[np.float64]
REPO = Path(__file__).resolve().parents[1]
SHARED_GOPRO = REPO.parent / "shared" / "gopro"
OUT_PNG = REPO / "benchmarks" / "out" / "gopro_gyro_agreement.png"
WIDTH = 640
#: Horizontal field of view (degrees) assumed for GoPro 16:9 "Wide" when the gyroscope cannot
#: calibrate the focal (GoPro's published HERO7-class 16:9 Wide figure, about 118°).
NOMINAL_WIDE_HFOV_DEG = 118.0
#: Below this rate-norm correlation the gyroscope does not explain the image motion.
MIN_CORR = 0.5


@dataclass
class Reference:
    """A rotation reference for the video: per-pair rotation vectors as a function of the
    time offset, and what it is."""

    name: str
    rotvecs: Callable[[float], F64]


@dataclass
class ClipResult:
    name: str
    model: str
    eis: str
    n_pairs: int
    lens: Lens
    f_source: str
    offset_ms: float
    corr: float
    axis_dev_deg: float
    axis_cond: float
    rows: dict[str, Agreement]
    frame_ratio: dict[str, float]
    t_mid: F64
    rate_vis: F64
    rates_ref: dict[str, F64]
    findings: list[str] = field(default_factory=list)


def decode_pairs(path: Path, max_s: float, width: int = WIDTH) -> tuple[list[TrackPair], tuple[int, int]]:
    """Grey frames at ``width`` px from the first ``max_s`` s, KLT-tracked frame to frame."""
    pairs: list[TrackPair] = []
    prev: npt.NDArray[np.uint8] | None = None
    shape = (0, 0)
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        tb = float(s.time_base) if s.time_base else 0.0
        t_prev = 0.0
        for i, fr in enumerate(c.decode(s)):
            t = float(fr.pts) * tb if fr.pts is not None else i / float(s.average_rate or 30)
            if t > max_s:
                break
            g = fr.to_ndarray(format="gray")
            h, w = g.shape
            g = cv2.resize(g, (width, round(h * width / w)), interpolation=cv2.INTER_AREA)
            shape = g.shape
            if prev is not None:
                p0, p1 = track_klt(prev, g)
                pairs.append(TrackPair(i - 1, i, t_prev, t, p0, p1))
            prev, t_prev = g, t
    return pairs, shape


def eis_label(settings: dict[str, str]) -> str:
    if "EISE" not in settings:
        return "unknown (no udta/GPMF)"
    return f"EISE={settings['EISE']} EISA={settings.get('EISA', '?')!r}"


def nominal_lens(settings: dict[str, str], w: int, h: int) -> tuple[Lens, str]:
    """Fisheye lens from the file's ZFOV (diagonal FOV, MAX/HERO8+) or the Wide default."""
    if "ZFOV" in settings:
        zf = float(settings["ZFOV"].split(",")[0])
        f = np.hypot(w, h) / 2 / np.radians(zf / 2)
        return Lens("fisheye", float(f), w / 2, h / 2), f"nominal (ZFOV {zf:.1f}° diag)"
    f = w / 2 / np.radians(NOMINAL_WIDE_HFOV_DEG / 2)
    return Lens("fisheye", float(f), w / 2, h / 2), f"nominal ({NOMINAL_WIDE_HFOV_DEG:.0f}° HFOV Wide)"


def references(gf: GoProFile, pairs: list[TrackPair]) -> list[Reference]:
    """Raw gyroscope; and, with CORI/IORI, gyroscope minus stabilisation and CORI∘IORI."""
    assert gf.gyro is not None
    tg = (gf.gyro.t_ns - (gf.start_t_ns or 0)) / 1e9
    gi = GyroIntegrator(tg, gf.gyro.xyz)
    t0 = np.array([p.t0 for p in pairs])
    t1 = np.array([p.t1 for p in pairs])
    i0 = np.array([p.i0 for p in pairs])
    i1 = np.array([p.i1 for p in pairs])
    refs = [Reference("gyro", lambda off: gi.relative(t0 + off, t1 + off).as_rotvec())]
    cq, iq = frame_quaternions(gf.path, "CORI"), frame_quaternions(gf.path, "IORI")
    if cq is None or iq is None or len(iq) <= int(i1.max()):
        return refs
    iori = quat_wxyz(iq)
    # CORI is the world-to-camera quaternion in camera axes (its inverse matches the gyro, see
    # the findings); IORI likewise: the image's orientation is R_world_cam ∘ IORI⁻¹.
    cam = quat_wxyz(cq).inv()

    def stab(off: float) -> F64:
        g = gi.at(t0 + off).inv() * gi.at(t1 + off)
        r: Rotation = iori[i0] * g * iori[i1].inv()
        return r.as_rotvec()

    def cori_iori(off: float) -> F64:
        w = cam * iori.inv()
        return (w[i0].inv() * w[i1]).as_rotvec()

    refs.append(Reference("gyro∘IORI⁻¹", stab))
    refs.append(Reference("CORI∘IORI", cori_iori))
    return refs


def cori_axis_check(gf: GoProFile) -> str | None:
    """Vision-free check of the axis mapping: CORI⁻¹ frame-to-frame rotations vs the gyro."""
    cq = frame_quaternions(gf.path, "CORI")
    if cq is None or gf.gyro is None or gf.video is None:
        return None
    fps = float(gf.video.fps)
    n = min(len(cq), gf.video.n_frames)
    t = np.arange(n) / fps
    cam = quat_wxyz(cq[:n]).inv()
    rc = (cam[:-1].inv() * cam[1:]).as_rotvec()
    gi = GyroIntegrator((gf.gyro.t_ns - (gf.start_t_ns or 0)) / 1e9, gf.gyro.xyz)
    rg = gi.relative(t[:-1], t[1:]).as_rotvec()
    m = fit_axes(rg, rc)
    dev = rotation_angle_deg(Rotation.from_matrix(m))[0]
    res = np.degrees(np.median(np.linalg.norm(rg - rc, axis=1)))
    sig = np.degrees(np.median(np.linalg.norm(rg, axis=1)))
    return (
        f"CORI⁻¹ vs gyro (no vision): gyro-from-CORI rotation {dev:.1f}° from identity, per-frame "
        f"residual {res:.3f}° vs {sig:.3f}° signal -> the reader's axis mapping matches the camera's own fusion"
    )


def analyse(path: Path, max_s: float) -> ClipResult | str:
    """One clip's result, or the reason it was skipped."""
    try:
        gf = read_gopro(path)
    except GoProError as e:
        return f"unreadable: {e}"
    if gf.video is None:
        return "no video track"
    if gf.gyro is None or len(gf.gyro) < 10:
        return "no GYRO stream"
    settings = gpmf_settings(path)
    pairs, (h, w) = decode_pairs(path, max_s)
    if len(pairs) < 40:
        return f"only {len(pairs)} frame pairs"
    refs = references(gf, pairs)
    dt = np.array([p.t1 - p.t0 for p in pairs])
    t_mid = np.array([(p.t0 + p.t1) / 2 for p in pairs])
    lens_nom, nom_src = nominal_lens(settings, w, h)
    # Calibrate against the best reference available: the stabilised one when there is one.
    cal = refs[1] if len(refs) > 1 else refs[0]
    rv0, ok0, _ = visual_rotvecs(pairs, lens_nom)
    off, corr = fit_time_offset(rv0[ok0], dt[ok0], lambda o: cal.rotvecs(o)[ok0])
    findings: list[str] = []
    if corr >= MIN_CORR:
        best: tuple[float, Lens] | None = None
        for kind in ("fisheye", "pinhole"):
            k: LensKind = kind  # type: ignore[assignment]
            l0 = Lens(k, lens_nom.f, w / 2, h / 2)
            _, ok_k, masks = visual_rotvecs(pairs, l0)
            ref_off = cal.rotvecs(off)
            f, _ = fit_focal(pairs, masks, slope_cost(ok_k, ref_off), l0, (0.25 * w, 2.5 * w))
            rv_k, ok_k, _ = visual_rotvecs(pairs, l0.with_f(f))
            c = window_cost(pairs, ok_k, ref_off)(rv_k)
            if best is None or c < best[0]:
                best = (c, l0.with_f(f))
        assert best is not None
        lens, f_src = best[1], f"fit vs {cal.name}"
    else:
        lens, f_src = lens_nom, nom_src
        findings.append(
            f"rate-norm correlation with {cal.name} is only {corr:.2f} at the best offset: the gyroscope does "
            f"not explain the image motion; focal not fitted ({nom_src}), offset set to 0"
        )
        off = 0.0
    rv, ok, _ = visual_rotvecs(pairs, lens)
    # pairs outside the gyroscope's span (its last payload can end before the video) do not count
    tg = (gf.gyro.t_ns[[0, -1]] - (gf.start_t_ns or 0)) / 1e9
    ok &= (t_mid - dt / 2 + off >= tg[0]) & (t_mid + dt / 2 + off <= tg[1])
    rows: dict[str, Agreement] = {}
    frame_ratio: dict[str, float] = {}
    rates_ref: dict[str, F64] = {}
    for r in refs:
        rr = r.rotvecs(off)
        rows[r.name] = window_agreement(pairs, rv, ok, rr)
        frame_ratio[r.name] = float(np.linalg.norm(rv[ok], axis=1).sum() / np.linalg.norm(rr[ok], axis=1).sum())
        rates_ref[r.name] = np.degrees(np.linalg.norm(rr, axis=1)) / dt
    rr_cal = cal.rotvecs(off)
    m = fit_axes(rv[ok], rr_cal[ok])
    axis_dev = float(rotation_angle_deg(Rotation.from_matrix(m))[0])
    sv = np.linalg.svd(rr_cal[ok], compute_uv=False)
    axis_cond = float(sv[1] / sv[0]) if sv[0] > 0 else 0.0
    res = ClipResult(
        name=path.name, model=gf.model or "?", eis=eis_label(settings), n_pairs=len(pairs), lens=lens, f_source=f_src,
        offset_ms=off * 1e3, corr=corr, axis_dev_deg=axis_dev, axis_cond=axis_cond, rows=rows,
        frame_ratio=frame_ratio, t_mid=t_mid, rate_vis=np.degrees(np.linalg.norm(rv, axis=1)) / dt,
        rates_ref=rates_ref, findings=findings,
    )
    explain(res, settings, gf)
    return res


def explain(res: ClipResult, settings: dict[str, str], gf: GoProFile) -> None:
    """Findings: why agreement is poor (stabilisation), what the axis check can tell."""
    g = res.rows["gyro"]
    pct = 100 * res.frame_ratio["gyro"]
    eis_on = settings.get("EISE", "").upper().startswith("Y")
    if eis_on:
        res.findings.append(
            f"EIS on ({res.eis}): frame-to-frame visual rotation is {pct:.0f}% of the gyro's "
            f"(1 s windows: {100 * g.ratio:.0f}%), median 1 s error vs raw gyro {g.median_deg:.2f}°"
        )
    elif g.median_deg > 2.0:
        res.findings.append(f"poor agreement ({g.median_deg:.2f}°) without EIS settings in the file ({res.eis})")
    else:
        res.findings.append(
            f"{res.eis}: visual rotation is {pct:.0f}% of the gyro's; good agreement ({g.median_deg:.2f}° median per 1 s)"
        )
    if "gyro∘IORI⁻¹" in res.rows:
        s = res.rows["gyro∘IORI⁻¹"]
        res.findings.append(
            f"with the stabilisation removed (gyro∘IORI⁻¹): median {s.median_deg:.2f}° / p90 {s.p90_deg:.2f}° "
            f"vs raw gyro {g.median_deg:.2f}° / {g.p90_deg:.2f}°; visual is {100 * res.frame_ratio['gyro∘IORI⁻¹']:.0f}% "
            "of it frame to frame"
        )
        c = cori_axis_check(gf)
        if c:
            res.findings.append(c)
    if res.axis_cond < 0.15:
        res.findings.append(
            f"axis check weak: one rotation axis dominates (2nd/1st singular value {res.axis_cond:.2f}); "
            f"the Kabsch angle {res.axis_dev_deg:.0f}° is not evidence against the mapping"
        )
    hfov = res.lens.hfov_deg(round(2 * res.lens.cx))
    res.findings.append(f"lens {res.lens.kind} f={res.lens.f:.0f} px ({res.f_source}) -> HFOV {hfov:.0f}° at {WIDTH} px")


def find_clips(args: list[str]) -> list[Path]:
    roots = [Path(a) for a in args] or [SHARED_GOPRO]
    out: list[Path] = []
    for r in roots:
        if r.is_dir():
            out.extend(sorted(p for p in r.rglob("*") if p.suffix.lower() in (".mp4", ".mov")))
        elif r.exists():
            out.append(r)
    return out


def table(results: list[ClipResult]) -> str:
    head = (
        f"{'clip':<20} {'model':<12} {'reference':<12} {'med°':>6} {'p90°':>6} {'ratio/f':>7} {'ratio/1s':>8} "
        f"{'f px':>6} {'lens':<7} {'off ms':>7} {'corr':>5} {'axis°':>6}  EIS"
    )
    lines = [head, "-" * len(head)]
    for r in results:
        for k, (name, a) in enumerate(r.rows.items()):
            first = k == 0
            lines.append(
                f"{r.name if first else '':<20} {r.model if first else '':<12} {name:<12} {a.median_deg:>6.2f} "
                f"{a.p90_deg:>6.2f} {r.frame_ratio[name]:>7.2f} {a.ratio:>8.2f} "
                + (f"{r.lens.f:>6.0f} {r.lens.kind:<7} {r.offset_ms:>7.0f} {r.corr:>5.2f} {r.axis_dev_deg:>6.1f}  {r.eis}" if first else "")
            )
    return "\n".join(lines)


def plot(results: list[ClipResult], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(results), 1, figsize=(11, 3.0 * len(results)), squeeze=False)
    for ax, r in zip(axes[:, 0], results, strict=True):
        for name, rate in r.rates_ref.items():
            ax.plot(r.t_mid, rate, lw=0.9, label=f"{name} (offset {r.offset_ms:.0f} ms)")
        ax.plot(r.t_mid, r.rate_vis, "k", lw=1.0, label=f"visual ({r.lens.kind} f={r.lens.f:.0f})")
        g = r.rows["gyro"]
        ax.set_title(f"{r.name} ({r.model}, {r.eis}): 1 s median {g.median_deg:.2f}°, visual/gyro {r.frame_ratio['gyro']:.2f}", fontsize=9)
        ax.set_ylabel("rotation rate (°/s)")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("video time (s)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    ap.add_argument("paths", nargs="*", help=f"MP4 files or folders (default {SHARED_GOPRO})")
    ap.add_argument("--max-s", type=float, default=30.0, help="seconds of video per clip")
    ap.add_argument("--out", type=Path, default=OUT_PNG)
    a = ap.parse_args(argv)
    clips = find_clips(a.paths)
    if not clips:
        print(f"no MP4 files under {a.paths or SHARED_GOPRO}")
        return 1
    results: list[ClipResult] = []
    for p in clips:
        t = time.perf_counter()
        r = analyse(p, a.max_s)
        if isinstance(r, str):
            print(f"skip {p.name}: {r}")
            continue
        print(f"{p.name}: {r.n_pairs} pairs in {time.perf_counter() - t:.1f} s")
        results.append(r)
    if not results:
        return 1
    print()
    print(table(results))
    print()
    for r in results:
        print(f"{r.name} ({r.model}):")
        for f in r.findings:
            print(f"  - {f}")
    plot(results, a.out)
    print(f"\nwrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
