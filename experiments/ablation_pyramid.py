"""Table 1 ablation: the collision QP backward by QR (ours) vs the dense KKT (baseline).

``--scene paper`` (the default) is the paper's own Table 1 scene
(:func:`diffcloth.builtin_scenes.table1_scene`: its conf ``demo_collision.json`` and its saved
cloth frames at 16x16, 32x32 and 64x64 cells, a stiff, limp sheet inside an upside-down square
pyramid, read in the paper's convention with :meth:`ModelOptions.paper`, its proximity and its
impact rules); ``--scene pyramid`` is the project's grid cloth thrown into a pyramid (any n).
The rollout keeps gradients; a loss on the final positions and velocities is backpropagated
with every impact zone's backward run both ways on the same QP
(:func:`diffcloth.collision.compare_backwards`). Per QP: the matrix size (KKT: n + m unknowns;
QR: the active rank) and the wall time of each route, over all QPs and over the QPs in the
paper's regime (KKT size within a factor 2 of the paper's mean at that mesh). Also the whole
step's forward (physics, detection, response) and backward times against the paper's code
(measured on a 2-core machine like this one), and the per-QP QR backward time against zone
size against the paper's per-QP figures. Each QP is timed once inside the backward; the same
backward calls are then replayed twice (QR only) and each QP's best time is reported as well,
a figure steadier against the slow spells of a shared machine.

    python experiments/ablation_pyramid.py [--scene paper|pyramid] [--sizes 16 32 64]
        [--steps 50 50 3] [--quick]

The paper's demo (demo/demo_collision.py) times one step from the saved frame; the default
here runs the conf's whole second (50 steps) at 16x16 and 32x32 for more QPs of each size, and
3 steps at 64x64, whose frame is a sheet falling at 12 m/s (some 40 s a step). The pyramid's
defaults (60 26 11) run each mesh into heavy crumpling; longer runs merge its impact zones
further (at 32x32 about the 29th step has one zone of some 19000 impacts, which fails fast and
falls back, see the README's limitations).

Writes results/ablation.json (after every size, ``"partial": true`` until the end) and
results/ablation.png; prints the table beside the paper's ("-" for sizes the paper has no
entry for). The output folder is checked before any run.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time
import warnings
from pathlib import Path

import torch

import diffcloth as dc
from diffcloth import collision
from diffcloth.builtin_scenes import TABLE1_RESOLUTIONS, pyramid_scene, table1_scene
from diffcloth.runinfo import ArgumentParser, machine_info, output_dir, positive_int, save_json

ROOT = Path(__file__).resolve().parents[1]

f64 = torch.float64

# Liang et al. 2019, Table 1: per-QP backward, mean (std)
PAPER = {
    "16x16": dict(baseline_size=(599, 76), baseline_s=(0.33, 0.13), ours_size=(66, 26),
                  ours_s=(0.013, 0.0019), ratio=8.9, speedup=25),
    "32x32": dict(baseline_size=(1326, 23), baseline_s=(1.2, 0.10), ours_size=(97, 24),
                  ours_s=(0.011, 0.0023), ratio=13, speedup=112),
    "64x64": dict(baseline_size=(2024, 274), baseline_s=(4.6, 0.33), ours_size=(242, 47),
                  ours_s=(0.072, 0.011), ratio=8.3, speedup=64),
}
# The paper's own code, measured on a 2-core machine like this one: per step (forward s,
# backward s) and per QP backward
PAPER_STEP = {"16x16": ((40.0, 50.0), (1.0, 1.3)), "32x32": ((100.0, 100.0), (26.0, 26.0))}
PAPER_QP_MEAN_S = (0.4e-3, 0.45e-3)
PAPER_QP_LARGE = dict(variables=(570, 1137), seconds=(4e-3, 6.5e-3))
REPLAYS = 2  # extra QR-only timings of each QP, after the backward
# The QPs "in the paper's regime": KKT systems within this factor of the paper's mean size
REGIME = 2.0


def _ms(x):
    return 1e3 * x


def _mean_std(values):
    values = list(values)
    if not values:
        return float("nan"), float("nan")
    return statistics.fmean(values), (statistics.pstdev(values) if len(values) > 1 else 0.0)


SCENES = {"paper": table1_scene, "pyramid": pyramid_scene}


def run(n: int, steps: int, scene: str = "paper") -> dict:
    sim = dc.Simulator(SCENES[scene](n))
    s0 = sim.reset()
    v0 = s0.v.clone().requires_grad_()
    state = dc.State(x=s0.x, v=v0, obstacle_x=s0.obstacle_x)
    fwd, det, resp, impacts, fallbacks = [], [], [], [], 0
    with warnings.catch_warnings(), collision.record_status() as log:
        warnings.simplefilter("ignore", RuntimeWarning)  # counted below
        for _ in range(steps):
            t0 = time.perf_counter()
            state = sim.step(state)
            fwd.append(time.perf_counter() - t0)
            st = log[-1]
            det.append(st.detection_seconds)
            resp.append(st.response_seconds)
            impacts.append(st.impacts)
            fallbacks += int(st.fallback)
    w = torch.linspace(0.5, 1.5, state.x.numel(), dtype=f64).reshape(state.x.shape)
    loss = (w * state.x).sum() + 0.1 * (state.v ** 2).sum()
    collision.reset_collision_stats()
    with (collision.recording_stats(), collision.compare_backwards(),
          collision.capture_zone_backwards() as calls):  # keeps each zone backward call
        t0 = time.perf_counter()
        loss.backward()
        backward_s = time.perf_counter() - t0
    rec = collision.collision_stats()
    qr, kkt = rec[0::2], rec[1::2]  # consecutive pairs: the same QP both ways
    assert len(qr) == len(kkt) and bool((qr[:, 0] == 0).all()) and bool((kkt[:, 0] == 1).all())
    assert bool((qr[:, 2] == kkt[:, 2]).all())  # each pair is one QP
    # Each QP is timed once above, inside the backward. A shared machine has slow spells
    # that can double a single timing, so the same backward calls are replayed (QR only) and
    # each QP's best time kept as a second, steadier figure.
    best = qr[:, 3].clone()
    for _ in range(REPLAYS):
        collision.reset_collision_stats()
        with collision.recording_stats():
            for call in calls:
                call.replay()
        again = collision.collision_stats()
        assert bool((again[:, 2] == qr[:, 2]).all())  # the same QPs, in the same order
        best = torch.minimum(best, again[:, 3])
    keep = qr[:, 1] > 0  # zones with an active constraint
    qr, kkt, best = qr[keep], kkt[keep], best[keep]
    # Zones too large for the dense KKT (collision.COMPARE_MAX_SIZE unknowns) have no
    # baseline time: the table compares the QPs timed both ways, and reports the others.
    big = torch.isnan(kkt[:, 3])
    qr_all, kkt_big = qr, kkt[big]
    qr, kkt = qr[~big], kkt[~big]
    ours_size, base_size = _mean_std(qr[:, 1].tolist()), _mean_std(kkt[:, 1].tolist())
    ours_t, base_t = _mean_std(qr[:, 3].tolist()), _mean_std(kkt[:, 3].tolist())
    qp_total = float(rec[:, 3].nan_to_num().sum())
    kkt_total = float(rec[1::2, 3].nan_to_num().sum())
    mesh = f"{n}x{n}"
    row = {
        "mesh": mesh, "scene": scene, "vertices": sim.num_vertices, "steps": steps,
        "qp_count": int(len(qr)),
        "baseline_size_mean": base_size[0], "baseline_size_std": base_size[1],
        "ours_size_mean": ours_size[0], "ours_size_std": ours_size[1],
        "baseline_time_mean": base_t[0], "baseline_time_std": base_t[1],
        "ours_time_mean": ours_t[0], "ours_time_std": ours_t[1],
        "size_ratio": base_size[0] / ours_size[0] if len(qr) else float("nan"),
        "speedup": base_t[0] / ours_t[0] if len(qr) else float("nan"),
        "speedup_median_per_qp": (float((kkt[:, 3] / qr[:, 3]).median()) if len(qr)
                                  else float("nan")),
        # The backward without the QPs (implicit-step adjoints, impact geometry, autograd).
        "physics_backward_time_mean": (backward_s - qp_total) / steps,
        "backward_per_step_s": (backward_s - kkt_total) / steps,  # as run with QR only
        "forward_per_step_s": statistics.fmean(fwd),
        "forward_per_step_max_s": max(fwd),
        "detection_per_step_s": statistics.fmean(det),
        "response_per_step_s": statistics.fmean(resp),
        "impacts_per_step_mean": statistics.fmean(impacts),
        "impacts_per_step_max": max(impacts),
        "fallback_steps": fallbacks,
        "qp_variables": qr[:, 2].tolist(), "qp_qr_seconds": qr[:, 3].tolist(),
        "qp_kkt_seconds": kkt[:, 3].tolist(),
        "kkt_skipped_count": int(big.sum()),
        "kkt_skipped_size_min": int(kkt_big[:, 1].min()) if bool(big.any()) else None,
        "kkt_skipped_qr_time_mean": float(qr_all[big, 3].mean()) if bool(big.any()) else None,
        "kkt_skipped_variables": qr_all[big, 2].tolist(),
        "kkt_skipped_qr_seconds": qr_all[big, 3].tolist(),
    }
    lo, hi = PAPER_QP_LARGE["variables"]
    large = (qr_all[:, 2] >= lo) & (qr_all[:, 2] <= hi)  # every QR-timed zone of that size
    row["qr_time_large_zones_mean"] = (float(qr_all[large, 3].mean()) if bool(large.any())
                                       else None)
    row["large_zone_count"] = int(large.sum())
    # Zone size for zone size: the paper's time for a zone of n variables, read off its
    # 4-6.5 ms over 570-1137 variables by linear interpolation, over ours.
    (t_lo, t_hi) = PAPER_QP_LARGE["seconds"]
    paper_t = t_lo + (t_hi - t_lo) * (qr_all[large, 2] - lo) / (hi - lo)
    for suffix, times in (("", qr_all[large, 3]), ("_best_of_replays", best[large])):
        ratio = (paper_t / times).tolist()
        row["large_zone_speedup_vs_paper" + suffix] = ratio
        row["large_zone_speedup_min" + suffix] = min(ratio) if ratio else None
        row["large_zone_speedup_below_10x" + suffix] = sum(r < 10 for r in ratio)
    row["qp_qr_seconds_best_of_replays"] = best.tolist()
    row["replays"] = REPLAYS
    row["qp_kkt_sizes"] = kkt[:, 1].tolist()
    row["qp_qr_ranks"] = qr[:, 1].tolist()
    row.update(_regime(mesh, kkt[:, 1], qr[:, 1], kkt[:, 3], qr[:, 3], best[~big]))
    if mesh in PAPER_STEP:
        (f_lo, f_hi), (b_lo, b_hi) = PAPER_STEP[mesh]
        ours = row["forward_per_step_s"] + row["backward_per_step_s"]
        row["step_speedup_vs_paper"] = [(f_lo + b_lo) / ours, (f_hi + b_hi) / ours]
    return row


def _regime(mesh, kkt_size, qr_rank, kkt_s, qr_s, qr_best_s) -> dict:
    """The QPs (timed both ways) whose KKT system lies within a factor REGIME of the paper's
    mean KKT size for the mesh: their count, mean (std) sizes, mean times and speedups (the
    mean times' ratio; the median of the per-QP ratios; the same with each QP's best QR
    time). Empty for a mesh the paper has no entry for."""
    p = PAPER.get(mesh)
    if p is None:
        return {}
    target = p["baseline_size"][0]
    sel = (kkt_size >= target / REGIME) & (kkt_size <= target * REGIME)
    out = {"regime_kkt_size_range": [target / REGIME, target * REGIME],
           "regime_qp_count": int(sel.sum())}
    if not bool(sel.any()):
        return out
    k_size, q_rank = _mean_std(kkt_size[sel].tolist()), _mean_std(qr_rank[sel].tolist())
    k_t, q_t = float(kkt_s[sel].mean()), float(qr_s[sel].mean())
    q_best = float(qr_best_s[sel].mean())
    out.update({
        "regime_baseline_size_mean": k_size[0], "regime_baseline_size_std": k_size[1],
        "regime_ours_size_mean": q_rank[0], "regime_ours_size_std": q_rank[1],
        "regime_baseline_time_mean": k_t, "regime_ours_time_mean": q_t,
        "regime_ours_best_time_mean": q_best,
        "regime_speedup": k_t / q_t, "regime_speedup_best_of_replays": k_t / q_best,
        "regime_speedup_median_per_qp": float((kkt_s[sel] / qr_s[sel]).median()),
        "regime_speedup_min_per_qp": float((kkt_s[sel] / qr_s[sel]).min()),
    })
    return out


def _paper(p, key, width, fmt="d", scale=1.0):
    """The paper's figure ``p[key]`` (its mean for a (mean, std) pair) in brackets, or ``-``
    in its place for a mesh size the paper has no entry for."""
    if p is None:
        return f"[{'-':>{width}}]"
    value = p[key][0] if isinstance(p[key], tuple) else p[key]
    return f"[{value * scale if scale != 1.0 else value:{width}{fmt}}]"


def print_table(rows):
    print("\nTable 1 (per-QP backward, mean (std)); paper's numbers in [brackets], [-] where "
          "the paper has no such mesh")
    print(f"{'mesh':>6} | {'baseline size':>20} | {'baseline ms':>22} | {'ours size':>16} | "
          f"{'ours ms':>20} | {'size ratio':>12} | {'speedup':>12} | {'QPs':>5}")
    for r in rows:
        p = PAPER.get(r["mesh"])
        print(f"{r['mesh']:>6} | {r['baseline_size_mean']:6.0f} ({r['baseline_size_std']:4.0f})"
              f" {_paper(p, 'baseline_size', 4)} | {_ms(r['baseline_time_mean']):7.2f} "
              f"({_ms(r['baseline_time_std']):6.2f}) {_paper(p, 'baseline_s', 4, '.0f', 1e3)} | "
              f"{r['ours_size_mean']:5.0f} ({r['ours_size_std']:3.0f}) "
              f"{_paper(p, 'ours_size', 3)} | "
              f"{_ms(r['ours_time_mean']):6.3f} ({_ms(r['ours_time_std']):5.3f}) "
              f"{_paper(p, 'ours_s', 3, '.0f', 1e3)} | {r['size_ratio']:5.1f} "
              f"{_paper(p, 'ratio', 4, '.1f')} | "
              f"{r['speedup']:5.0f} {_paper(p, 'speedup', 3)} | {r['qp_count']:5d}")
    print(f"\nThe QPs in the paper's regime (KKT size within {REGIME:g}x of the paper's mean); "
          "speedup: mean KKT time over mean QR time (best of the QR timings), median and "
          "smallest per QP")
    for r in rows:
        if "regime_qp_count" not in r:
            continue
        lo, hi = r["regime_kkt_size_range"]
        line = f"{r['mesh']:>6}: KKT {lo:.0f}-{hi:.0f}: {r['regime_qp_count']} QPs"
        if r["regime_qp_count"]:
            p = PAPER[r["mesh"]]
            line += (f", KKT size {r['regime_baseline_size_mean']:.0f} "
                     f"({r['regime_baseline_size_std']:.0f}) {_paper(p, 'baseline_size', 4)}, "
                     f"QR rank {r['regime_ours_size_mean']:.0f} "
                     f"({r['regime_ours_size_std']:.0f}) {_paper(p, 'ours_size', 3)}, KKT "
                     f"{_ms(r['regime_baseline_time_mean']):.1f} ms "
                     f"{_paper(p, 'baseline_s', 4, '.0f', 1e3)}, QR "
                     f"{_ms(r['regime_ours_time_mean']):.3f} ms "
                     f"{_paper(p, 'ours_s', 3, '.0f', 1e3)}, speedup "
                     f"{r['regime_speedup']:.0f} ({r['regime_speedup_best_of_replays']:.0f}) "
                     f"{_paper(p, 'speedup', 3)}, median {r['regime_speedup_median_per_qp']:.0f}, "
                     f"min {r['regime_speedup_min_per_qp']:.0f}")
        print(line)
    print("\nPer step (s): forward = physics + detection + response; backward as run with QR")
    for r in rows:
        line = (f"{r['mesh']:>6}: forward {r['forward_per_step_s']:.3f} (max "
                f"{r['forward_per_step_max_s']:.2f}; detection {r['detection_per_step_s']:.3f}, "
                f"response {r['response_per_step_s']:.3f}), backward "
                f"{r['backward_per_step_s']:.3f} (physics and geometry "
                f"{r['physics_backward_time_mean']:.3f}), impacts/step "
                f"{r['impacts_per_step_mean']:.0f} (max {r['impacts_per_step_max']}), "
                f"fallback steps {r['fallback_steps']}")
        if r["kkt_skipped_count"]:
            line += (f"; {r['kkt_skipped_count']} zone(s) of {r['kkt_skipped_size_min']}+ "
                     f"KKT unknowns not timed by the dense KKT (QR mean "
                     f"{_ms(r['kkt_skipped_qr_time_mean']):.2f} ms there)")
        if "step_speedup_vs_paper" in r:
            lo, hi = r["step_speedup_vs_paper"]
            line += f"; whole step {lo:.0f}-{hi:.0f}x faster than the paper's code"
        print(line)
    print(f"\nPer-QP QR backward vs the paper's code ({_ms(PAPER_QP_MEAN_S[0]):.2f}-"
          f"{_ms(PAPER_QP_MEAN_S[1]):.2f} ms mean; {_ms(PAPER_QP_LARGE['seconds'][0]):.1f}-"
          f"{_ms(PAPER_QP_LARGE['seconds'][1]):.1f} ms for zones of 570-1137 variables):")
    for r in rows:
        large = r["qr_time_large_zones_mean"]
        print(f"{r['mesh']:>6}: mean {_ms(r['ours_time_mean']):.3f} ms "
              f"({PAPER_QP_MEAN_S[0] / r['ours_time_mean']:.1f}x faster); zones of 570-1137 "
              f"variables: " + (f"{r['large_zone_count']}, mean {_ms(large):.3f} ms "
                                f"({PAPER_QP_LARGE['seconds'][0] / large:.0f}x faster than "
                                f"4 ms; zone by zone against the paper's time interpolated at "
                                f"its size: min {r['large_zone_speedup_min']:.1f}x, "
                                f"{r['large_zone_speedup_below_10x']} below 10x; best of "
                                f"{r['replays'] + 1} timings: min "
                                f"{r['large_zone_speedup_min_best_of_replays']:.1f}x, "
                                f"{r['large_zone_speedup_below_10x_best_of_replays']} below "
                                f"10x)" if large else "none"))


def plot(rows, path, scene="paper"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for r, c in zip(rows, itertools.cycle(f"C{k}" for k in range(10))):
        ax.scatter(r["qp_variables"], r["qp_kkt_seconds"], s=6, marker="x", color=c,
                   label=f"{r['mesh']} dense KKT")
        ax.scatter(r["qp_variables"], r["qp_qr_seconds"], s=6, color=c,
                   label=f"{r['mesh']} QR")
    lo, hi = PAPER_QP_LARGE["variables"]
    ax.fill_between([lo, hi], *PAPER_QP_LARGE["seconds"], color="gray", alpha=0.3,
                    label="paper's code, largest zones")
    ax.axhspan(*PAPER_QP_MEAN_S, color="red", alpha=0.2, label="paper's code, mean")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("QP variables n (3 x zone vertices)")
    ax.set_ylabel("backward wall time per QP (s)")
    ax.set_title("Collision QP backward: QR vs dense KKT, "
                 + ("the paper's Table 1 scene" if scene == "paper" else "pyramid scene"))
    ax.legend(fontsize=7, markerscale=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


# Steps per size by default: the paper's scene for the conf's whole second (50 steps) at 16x16
# and 32x32 and for 3 steps at 64x64 (some 40 s a step); the project's pyramid into heavy
# crumpling
DEFAULT_STEPS = {"paper": [50, 50, 3], "pyramid": [60, 26, 11]}


def build_parser() -> ArgumentParser:
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scene", choices=sorted(SCENES), default="paper",
                    help="paper: the paper's Table 1 scene (its conf and saved cloth frames, "
                         "meshes 16, 32, 64); pyramid: a grid cloth thrown into a pyramid "
                         "(any n)")
    ap.add_argument("--sizes", type=positive_int, nargs="+", default=[16, 32, 64],
                    help="cloth meshes, n for n x n cells (the paper has 16, 32 and 64)")
    ap.add_argument("--steps", type=positive_int, nargs="+", default=None,
                    help="steps per size (one value: all sizes); default: paper 50 50 3, "
                         "pyramid 60 26 11")
    ap.add_argument("--quick", action="store_true",
                    help="16x16, 2 steps of the paper's scene (12 of the pyramid; seconds)")
    ap.add_argument("--threads", type=positive_int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "results")
    return ap


def parse_args(argv=None):
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.quick:
        args.sizes, args.steps = [16], [2 if args.scene == "paper" else 12]
    if args.scene == "paper":
        bad = [n for n in args.sizes if n not in TABLE1_RESOLUTIONS]
        if bad:
            ap.error(f"--sizes: the paper's scene has the meshes "
                     f"{', '.join(map(str, TABLE1_RESOLUTIONS))}, got {bad[0]} "
                     f"(--scene pyramid takes any size)")
    if args.steps is None:
        default = dict(zip([16, 32, 64], DEFAULT_STEPS[args.scene], strict=True))
        args.steps = [default.get(n, DEFAULT_STEPS[args.scene][0]) for n in args.sizes]
    if len(args.steps) == 1:
        args.steps = args.steps * len(args.sizes)
    if len(args.steps) != len(args.sizes):
        ap.error(f"--steps: give one value or one per size ({len(args.sizes)}), got "
                 f"{len(args.steps)}")
    return args


def main(argv=None):
    args = parse_args(argv)
    try:
        out = output_dir(args.out)  # fail now rather than after the run
    except OSError as e:
        build_parser().error(str(e))
    torch.set_num_threads(args.threads)
    rows = []
    payload = {"machine": machine_info(), "threads": args.threads, "quick": args.quick,
               "scene": args.scene,
               "sizes": args.sizes, "steps": args.steps, "partial": True, "paper": PAPER,
               "rows": rows}
    for n, k in zip(args.sizes, args.steps, strict=True):
        t0 = time.perf_counter()
        rows.append(run(n, k, args.scene))
        save_json(out / "ablation.json", payload, indent=1)  # the sizes done so far
        print(f"{n}x{n}: {k} steps, {rows[-1]['qp_count']} QPs, {time.perf_counter() - t0:.0f} s",
              flush=True)
    payload["partial"] = False
    save_json(out / "ablation.json", payload, indent=1)
    print_table(rows)
    plot(rows, out / "ablation.png", args.scene)
    print(f"wrote {out / 'ablation.json'} and {out / 'ablation.png'}")
    return rows


if __name__ == "__main__":
    main()
