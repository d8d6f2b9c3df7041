"""Error against run time: the step's accuracy settings on three scenes.

Usage: python experiments/accuracy_vs_cost.py [--quick] [--scenes wind sphere pyramid]
                                              [--out DIR] [--no-plot] [--backend ray]
                                              [--address HOST:PORT] [--resume]

With ``--backend ray`` each scene's forward and gradient studies are Ray tasks
(:mod:`diffcloth.distributed`; their costs are then measured side by side with the other
tasks); the JSON is saved as each study ends (``"partial": true``), and ``--resume`` skips the
studies it holds.

Scenes: ``wind``, the cloth of the material estimation hanging in a 5 m/s wind (no contact);
``sphere``, a 1 m cloth dropped from 5 cm onto a sphere of radius 0.25 m (contact with an
obstacle, self-collision off); ``pyramid``, a 0.9 m cloth thrown down at 3 m/s into an
upside-down pyramid, where it crumples (self-contact). Each at dt 0.02 s by default.

Forward study: each setting is run over the scene's duration (0.6 s of wind or drape, 0.4 s of
crumpling: the motion stays close to the reference's that long; later, the flutter and the
crumpling amplify any difference, which a longer horizon would measure instead) and compared
with a converged reference (dt / 50, Newton iterations to a residual of 1e-10, the iterate of
the smallest residual where contact keeps them from converging; ``--quick``: dt / 10) every
0.04 s (the paper's frame time; a run whose steps are longer is interpolated linearly between
them): ``E(X)`` (the paper's trajectory error: the mean distance over those frames and over the
material points shared by every resolution, over the cloth's size) and the error of the final
state. The settings: dt from 1/40 to 5 times the default, 2 to 10 Newton iterations at the
default dt, and half and twice the default resolution (the reference is at the default
resolution). The cost is wall seconds per simulated second (1 thread, forward without the
autograd tape, the faster of two runs). The Pareto front, the default's place and the cheapest
setting within 1% E(X) are marked.

Gradient study (an 8x8 cloth at dt 0.005 s: 100 steps of wind, 60 of contact; ``--quick``: 4x4,
20 steps): the gradient of a trajectory loss (a fixed random weighting of every step's
positions) with respect to the density and the stretching stiffness (two scalar multipliers)
by: the exact backward; the backward without the derivative of the force Jacobian
(``Simulator(step_backward="no_jacobian_derivative")``); the dense KKT collision backward
instead of QR; truncated backpropagation over windows of 10 and 50 steps; and, on the wind
scene, the converged Newton step's exact backward. Each against central finite differences of
its own forward (relative steps 1e-4, 1e-5 and 1e-6; the 1e-5 one is the reference, their
spread says how smooth the loss is) and against the exact backward, with its backward time.

Writes ``accuracy_vs_cost.json`` and ``accuracy_vs_cost.png`` under ``--out`` (default
``results/``) and prints the tables (the Pareto front per scene, the gradients, the stage
breakdown of the default step).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
import warnings

import torch

import diffcloth as dc
from diffcloth import distributed, obstacles
from diffcloth.builtin_scenes import pyramid_scene, wind_scene
from diffcloth.runinfo import machine_info, save_json, save_study, script_output_dir

F64 = torch.float64
DT = 0.02  # the default dt of the three scenes
FRAME = 0.04  # positions compared every FRAME s (the paper's frame time), interpolated in time
CHUNK = 10 * DT  # a scene's duration is a multiple of this (every dt of the sweep divides it)
FULL = dict(resolution=16, resolutions=(8, 16, 32), ref_div=50, grad_resolution=8,
            durations=dict(wind=0.6, sphere=0.6, pyramid=0.4), grad_steps=dict(wind=100, sphere=60,
                                                                               pyramid=60),
            windows=(10, 50), dt_factors=(0.025, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0),
            newton=(2, 3, 5, 10))
QUICK = dict(resolution=8, resolutions=(4, 8, 16), ref_div=10, grad_resolution=4,
             durations=dict(wind=0.4, sphere=0.4, pyramid=0.2), grad_steps=dict(wind=20, sphere=20,
                                                                                pyramid=20),
             windows=(5, 10), dt_factors=(0.2, 1.0, 5.0), newton=(3,))
SIZES = dict(wind=1.0, sphere=1.0, pyramid=0.9)  # cloth size L of E(X), m
SCENES = tuple(SIZES)
REFERENCE_NEWTON = dict(newton_iterations=50, newton_tol=1e-10)
GRAD_DT = DT / 4  # the gradient study's dt: its horizons end before the motion turns chaotic


def make_scene(name: str, n: int, dt: float, duration: float) -> dc.Scene:
    """Scene ``name`` with an n x n cloth at time step ``dt`` over ``duration`` s."""
    steps = int(round(CHUNK / dt))
    if abs(steps * dt - CHUNK) > 1e-9 * CHUNK:
        raise ValueError(f"dt {dt} does not divide {CHUNK} s")
    frames = int(round(duration / CHUNK))
    if name == "wind":
        return wind_scene(resolution=n, frames=frames, frame_time=CHUNK, frame_steps=steps)
    if name == "sphere":
        cloth = dc.Cloth(dc.grid(n, n, size=1.0, origin=(-0.5, -0.5, 0.30)),
                         dc.Material.preset("gray-interlock"))
        sphere = dc.Obstacle(dc.Mesh(*obstacles.uv_sphere(0.25, rings=16, segments=32)))
        return dc.Scene(cloths=[cloth], obstacles=[sphere], frame_time=CHUNK,
                        frame_steps=steps, end_time=frames * CHUNK, self_collision=False)
    if name == "pyramid":
        return pyramid_scene(n).replace(frame_time=CHUNK, frame_steps=steps,
                                        end_time=frames * CHUNK)
    raise ValueError(f"unknown scene {name!r}; choose from {SCENES}")


def shared_points(n: int, coarse: int) -> torch.Tensor:
    """Indices in an n x n grid of the vertices of the coarse x coarse grid of the same cloth
    (vertex (i, j) of a grid of resolution r is j (r + 1) + i)."""
    if n % coarse:
        raise ValueError(f"resolution {n} is not a multiple of {coarse}")
    s = n // coarse
    i = torch.arange(coarse + 1) * s
    return (i[:, None] * (n + 1) + i[None, :]).reshape(-1)


def simulate(scene: dc.Scene, points: torch.Tensor, repeats: int = 1, **sim_options) -> dict:
    """:func:`simulate_once` ``repeats`` times (the same results): the fastest run's times."""
    runs = [simulate_once(scene, points, **sim_options) for _ in range(repeats)]
    return min(runs, key=lambda r: r["seconds"])


def simulate_once(scene: dc.Scene, points: torch.Tensor, **sim_options) -> dict:
    """Forward without the tape: the positions of ``points`` every ``FRAME`` s (linear in time
    between the steps around it), the wall time, the stage times of every step (summed) and
    the Newton residuals."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # fallbacks are counted instead
        sim = dc.Simulator(scene, **sim_options)
        state = sim.reset()
    frames = [state.x[points]]
    previous = state.x[points]
    stages, counts = {}, {}
    residual, fallbacks, seconds, finite, unconverged = 0.0, 0, 0.0, True, 0
    tol = sim_options.get("newton_tol", 0.0)
    num_steps = int(round(scene.end_time / sim.dt))
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for k in range(num_steps):
            t0 = time.perf_counter()
            state = sim.step(state)
            seconds += time.perf_counter() - t0
            s = state.status
            for key, val in s.stage_seconds.items():
                stages[key] = stages.get(key, 0.0) + val
            for key, val in s.stage_counts.items():
                counts[key] = counts.get(key, 0) + val
            residual = max(residual, s.newton_residual)
            unconverged += int(s.newton_residual > tol)
            fallbacks += int(s.fallback)
            if not torch.isfinite(state.x).all():
                finite = False
                break
            current = state.x[points].clone()
            t_prev, t_now = k * sim.dt, (k + 1) * sim.dt
            while len(frames) * FRAME <= t_now + 1e-9 * FRAME:
                a = (len(frames) * FRAME - t_prev) / sim.dt
                frames.append((1 - a) * previous + a * current)
            previous = current
    return dict(frames=torch.stack(frames) if finite else None, seconds=seconds,
                steps=num_steps, stages=stages, counts=counts, residual=residual,
                fallbacks=fallbacks, finite=finite, simulated=scene.end_time,
                unconverged=unconverged)


def errors(frames, reference, size) -> tuple[float, float]:
    """E(X) over the frames after the first, and the final state's mean error, over L."""
    if frames is None:
        return math.inf, math.inf
    d = (frames - reference).norm(dim=-1)
    return float(d[1:].mean() / size), float(d[-1].mean() / size)


def settings(cfg) -> list[dict]:
    n = cfg["resolution"]
    rows = [dict(sweep="dt", value=f, dt=DT * f, n=n, newton=1) for f in cfg["dt_factors"]]
    rows += [dict(sweep="newton", value=k, dt=DT, n=n, newton=k) for k in cfg["newton"]]
    rows += [dict(sweep="resolution", value=r, dt=DT, n=r, newton=1)
             for r in cfg["resolutions"] if r != n]
    for r in rows:
        r["default"] = r["sweep"] == "dt" and r["value"] == 1.0
        r["label"] = ("default" if r["default"] else
                      {"dt": f"dt x{r['value']:g}", "newton": f"Newton {r['value']}",
                       "resolution": f"{r['value']}x{r['value']}"}[r["sweep"]])
    return rows


def pareto(rows) -> list[str]:
    """Labels of the settings no other setting beats in both cost and E(X)."""
    front, best = [], math.inf
    for r in sorted(rows, key=lambda r: (r["cost"], r["ex"])):
        if r["ex"] < best:
            front.append(r["label"])
            best = r["ex"]
    return front


def forward_study(name: str, cfg) -> dict:
    n, coarse, duration = cfg["resolution"], min(cfg["resolutions"]), cfg["durations"][name]
    size = SIZES[name]
    t0 = time.perf_counter()
    ref = simulate(make_scene(name, n, DT / cfg["ref_div"], duration), shared_points(n, coarse),
                   **REFERENCE_NEWTON)
    print(f"  {name}: reference in {time.perf_counter() - t0:.1f} s ({ref['unconverged']} of "
          f"{ref['steps']} steps above 1e-10, largest residual {ref['residual']:.1e})",
          flush=True)
    rows = []
    for s in settings(cfg):
        newton = {} if s["newton"] == 1 else dict(newton_iterations=s["newton"], newton_tol=0.0)
        out = simulate(make_scene(name, s["n"], s["dt"], duration),
                       shared_points(s["n"], coarse), repeats=2, **newton)
        ex, final = errors(out["frames"], ref["frames"], size)
        row = dict(s, ex=ex, final=final, cost=out["seconds"] / out["simulated"],
                   ms_per_step=1e3 * out["seconds"] / out["steps"], finite=out["finite"],
                   fallbacks=out["fallbacks"], newton_residual=out["residual"])
        if s["default"]:
            row["stage_ms"] = {k: 1e3 * v / out["steps"] for k, v in out["stages"].items()}
            row["stage_counts"] = {k: v / out["steps"] for k, v in out["counts"].items()}
        rows.append(row)
        print(f"    {row['label']:<12} E(X) {100 * ex:8.3f}%  final {100 * final:8.3f}%  "
              f"{row['cost']:8.3f} s per simulated s", flush=True)
    front = pareto(rows)
    default = next(r for r in rows if r["default"])
    within = [r for r in rows if r["ex"] <= 0.01]
    cheapest = min(within, key=lambda r: r["cost"]) if within else None
    return dict(scene=name, resolution=n, duration=duration, size=size,
                reference=dict(dt=DT / cfg["ref_div"], **REFERENCE_NEWTON,
                               seconds=ref["seconds"], largest_residual=ref["residual"],
                               unconverged_steps=ref["unconverged"], steps=ref["steps"],
                               fallbacks=ref["fallbacks"]),
                settings=rows, pareto=front, default_on_front=default["label"] in front,
                cheapest_within_1pct=None if cheapest is None else dict(
                    label=cheapest["label"], ex=cheapest["ex"], cost=cheapest["cost"],
                    speed_vs_default=default["cost"] / cheapest["cost"]))


# --- gradients --------------------------------------------------------------------------------
def _loss_and_grad(sim: dc.Simulator, steps: int, weights: torch.Tensor, window: int | None,
                   scale: torch.Tensor | None = None, want_grad: bool = True):
    """The trajectory loss mean_k <weights_k, x_k> and its gradient in the (density,
    stretching) multipliers; ``window``: truncated backpropagation (the state detached every
    ``window`` steps)."""
    base = sim.parameters()
    scale = torch.ones(2, dtype=F64) if scale is None else scale
    scale = scale.clone().requires_grad_(want_grad)
    params = base.replace(density=base.density * scale[0],
                          stretching=base.stretching * scale[1])
    with warnings.catch_warnings(), torch.set_grad_enabled(want_grad):
        warnings.simplefilter("ignore", RuntimeWarning)
        state = sim.reset()
        loss = torch.zeros((), dtype=F64)
        t0 = time.perf_counter()
        for k in range(steps):
            if window is not None and k and k % window == 0:
                state = dataclasses.replace(state, x=state.x.detach(), v=state.v.detach())
            state = sim.step(state, params=params)
            loss = loss + (weights[k] * state.x).sum() / steps
        forward = time.perf_counter() - t0
        if not want_grad:
            return float(loss.detach()), None, forward, 0.0
        t0 = time.perf_counter()
        (grad,) = torch.autograd.grad(loss, scale)
        backward = time.perf_counter() - t0
    return float(loss.detach()), grad, forward, backward


FD_EPS = (1e-4, 1e-5, 1e-6)  # relative steps of the central differences; 1e-5 is the reference


def _central(sim, steps, weights, eps=1e-5) -> torch.Tensor:
    g = torch.zeros(2, dtype=F64)
    for i in range(2):
        e = torch.zeros(2, dtype=F64)
        e[i] = eps
        hi = _loss_and_grad(sim, steps, weights, None, 1 + e, want_grad=False)[0]
        lo = _loss_and_grad(sim, steps, weights, None, 1 - e, want_grad=False)[0]
        g[i] = (hi - lo) / (2 * eps)
    return g


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


def _finite_differences(sim, steps, weights) -> tuple[torch.Tensor, float]:
    """Central differences at FD_EPS: the 1e-5 one, and the largest relative difference of the
    others from it (how far the loss is from smooth at those scales)."""
    fds = {eps: _central(sim, steps, weights, eps) for eps in FD_EPS}
    fd = fds[1e-5]
    return fd, max(_rel(g, fd) for g in fds.values()), fds


def _timed_gradient(sim, steps, weights, window, repeats=2):
    """The gradient, and the fastest forward and backward of ``repeats`` runs."""
    runs = [_loss_and_grad(sim, steps, weights, window) for _ in range(repeats)]
    return runs[0][1], min(r[2] for r in runs), min(r[3] for r in runs)


def gradient_study(name: str, cfg) -> dict:
    n, steps = cfg["grad_resolution"], cfg["grad_steps"][name]
    scene = make_scene(name, n, GRAD_DT, math.ceil(steps * GRAD_DT / CHUNK) * CHUNK)
    gen = torch.Generator().manual_seed(0)
    weights = torch.randn((steps, (n + 1) ** 2, 3), generator=gen, dtype=F64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        exact_sim = dc.Simulator(scene)
    fd, spread, fds = _finite_differences(exact_sim, steps, weights)
    methods = [("exact", exact_sim, None),
               ("no_jacobian_derivative",
                dc.Simulator(scene, step_backward="no_jacobian_derivative"), None)]
    if exact_sim.collisions_enabled:
        methods.append(("kkt collision backward", dc.Simulator(scene, collision_backward="kkt"),
                        None))
    methods += [(f"truncated {w}", exact_sim, w) for w in cfg["windows"] if w < steps]
    rows, exact = [], None
    for label, sim, window in methods:
        g, fwd, bwd = _timed_gradient(sim, steps, weights, window)
        exact = g if label == "exact" else exact
        rows.append(dict(method=label, gradient=g.tolist(), forward_s=fwd, backward_s=bwd,
                         error_vs_fd=_rel(g, fd), error_vs_exact=_rel(g, exact),
                         error_vs_fd_each={f"{e:g}": _rel(g, f) for e, f in fds.items()}))
    if name == "wind":
        sim = dc.Simulator(scene, newton_iterations=100, newton_tol=1e-10)
        g, fwd, bwd = _timed_gradient(sim, steps, weights, None)
        fd_newton, spread_newton, fds_newton = _finite_differences(sim, steps, weights)
        rows.append(dict(method="Newton 1e-10 (its own model)", gradient=g.tolist(),
                         forward_s=fwd, backward_s=bwd, error_vs_fd=_rel(g, fd_newton),
                         error_vs_exact=_rel(g, exact), fd=fd_newton.tolist(),
                         fd_spread=spread_newton,
                         error_vs_fd_each={f"{e:g}": _rel(g, f) for e, f in fds_newton.items()}))
    print(f"    central differences: spread over eps {FD_EPS}: {spread:.1e}", flush=True)
    for r in rows:
        print(f"    {r['method']:<30} vs FD {r['error_vs_fd']:9.2e}  vs exact "
              f"{r['error_vs_exact']:9.2e}  backward {1e3 * r['backward_s']:8.1f} ms", flush=True)
    return dict(scene=name, resolution=n, steps=steps, fd=fd.tolist(), fd_spread=spread,
                fd_each={f"{e:g}": f.tolist() for e, f in fds.items()}, methods=rows)


# --- output -----------------------------------------------------------------------------------
def plot(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = result["forward"]
    fig, axes = plt.subplots(2, len(scenes), figsize=(5.2 * len(scenes), 8.4), squeeze=False)
    marks = dict(dt="o", newton="s", resolution="^")
    for j, sc in enumerate(scenes):
        ax = axes[0, j]
        rows = [r for r in sc["settings"] if math.isfinite(r["ex"]) and r["ex"] > 0]
        for sweep, m in marks.items():
            pts = [r for r in rows if r["sweep"] == sweep]
            ax.scatter([r["cost"] for r in pts], [100 * r["ex"] for r in pts], marker=m,
                       label=sweep, zorder=3)
            for r in pts:
                ax.annotate(r["label"], (r["cost"], 100 * r["ex"]), fontsize=7,
                            xytext=(3, 3), textcoords="offset points")
        front = sorted((r for r in rows if r["label"] in sc["pareto"]), key=lambda r: r["cost"])
        ax.plot([r["cost"] for r in front], [100 * r["ex"] for r in front], "k--", lw=0.8,
                label="Pareto front")
        d = next(r for r in rows if r["default"])
        ax.scatter([d["cost"]], [100 * d["ex"]], marker="*", s=220, c="red", zorder=4,
                   label="default")
        ch = sc["cheapest_within_1pct"]
        if ch is not None:
            ax.scatter([ch["cost"]], [100 * ch["ex"]], s=260, facecolors="none",
                       edgecolors="green", zorder=4, label="cheapest within 1%")
        ax.axhline(1.0, color="gray", lw=0.6, ls=":")
        ax.set(xscale="log", yscale="log", xlabel="wall s per simulated s (1 thread)",
               ylabel="E(X) against the reference, %", title=f"{sc['scene']}: forward")
        ax.legend(fontsize=7)
    for j, gs in enumerate(result["gradients"]):
        ax = axes[1, j]
        for r in gs["methods"]:
            for key, m in (("error_vs_fd", "o"), ("error_vs_exact", "x")):
                err = max(r[key], 1e-16)
                ax.scatter([1e3 * r["backward_s"]], [err], marker=m, zorder=3,
                           c="C0" if m == "o" else "C3")
            ax.annotate(r["method"], (1e3 * r["backward_s"], max(r["error_vs_fd"], 1e-16)),
                        fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.scatter([], [], marker="o", c="C0", label="against central FD")
        ax.scatter([], [], marker="x", c="C3", label="against the exact backward (1e-16: equal)")
        ax.axhline(max(gs["fd_spread"], 1e-16), color="gray", lw=0.6, ls=":",
                   label="central differences' spread over eps")
        ax.set(yscale="log", xlabel="backward ms",
               ylabel="relative gradient error",
               title=f"{gs['scene']}: gradient ({gs['steps']} steps of {1e3 * GRAD_DT:g} ms, "
                     f"{gs['resolution']}x{gs['resolution']})")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_tables(result):
    for sc in result["forward"]:
        print(f"\n{sc['scene']} ({sc['resolution']}x{sc['resolution']}, {sc['duration']} s; "
              f"reference dt {sc['reference']['dt']:g}, Newton to 1e-10)")
        print(f"  {'setting':<12} {'E(X) %':>9} {'final %':>9} {'s/sim s':>9} {'ms/step':>8} "
              f"{'front':>5}")
        for r in sorted(sc["settings"], key=lambda r: r["cost"]):
            print(f"  {r['label']:<12} {100 * r['ex']:9.3f} {100 * r['final']:9.3f} "
                  f"{r['cost']:9.3f} {r['ms_per_step']:8.2f} "
                  f"{'yes' if r['label'] in sc['pareto'] else '':>5}")
        ch = sc["cheapest_within_1pct"]
        print("  cheapest within 1% E(X): " + ("none" if ch is None else
              f"{ch['label']} ({100 * ch['ex']:.3f}%, {ch['speed_vs_default']:.2f}x the "
              "default's speed)"))
        d = next(r for r in sc["settings"] if r["default"])
        print("  default step, ms per stage: " + ", ".join(
            f"{k} {v:.2f}" for k, v in sorted(d["stage_ms"].items(), key=lambda kv: -kv[1])
            if v > 0))


def _study_job(job: dict) -> dict:
    """One scene's forward or gradient study (a task of its own), on one thread."""
    torch.set_num_threads(1)
    study = forward_study if job["study"] == "forward" else gradient_study
    return study(job["scene"], job["cfg"])


def _finished_studies(path, cfg) -> dict:
    """``--resume``: ``{(study, scene): result}`` of the studies saved in ``path``."""
    import json

    try:
        data = distributed.read_partial(path, json.loads(json.dumps(cfg)))
    except ValueError as e:
        raise SystemExit(f"accuracy_vs_cost.py: error: {e}") from None
    done = {(study, r["scene"]): r for study in ("forward", "gradients")
            for r in (data or {}).get(study, [])}
    print(f"--resume: {len(done)} finished", flush=True)
    return done


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small cloths, short runs")
    ap.add_argument("--scenes", nargs="+", choices=SCENES, default=list(SCENES))
    ap.add_argument("--out", default="results", help="folder for the JSON and the PNG")
    ap.add_argument("--no-plot", action="store_true", help="skip the picture")
    distributed.add_arguments(ap, "scenes' forward and gradient studies")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = QUICK if args.quick else FULL
    out = script_output_dir(args.out)
    t0 = time.perf_counter()
    result = dict(machine=machine_info(), threads=torch.get_num_threads(), quick=args.quick,
                  settings=cfg, forward=[], gradients=[])
    # each scene's two studies are independent jobs; the JSON is saved (partial) as they end
    jobs = [dict(study=study, scene=name) for name in args.scenes
            for study in ("forward", "gradients")]
    done = _finished_studies(out / "accuracy_vs_cost.json", cfg) if args.resume else {}

    def finished(job, res):
        done[job["study"], job["scene"]] = res
        for study in ("forward", "gradients"):
            result[study] = [done[study, n] for n in args.scenes if (study, n) in done]
        save_json(out / "accuracy_vs_cost.json", {**result, "partial": True})

    todo = [j for j in jobs if (j["study"], j["scene"]) not in done]
    if args.backend == "ray":
        try:
            distributed.run_tasks(_study_job, [dict(j, cfg=cfg) for j in todo],
                                  [f"{j['scene']} {j['study']}" for j in todo],
                                  address=args.address, max_retries=args.max_retries,
                                  on_result=lambda i, res: finished(todo[i], res))
        except distributed.TaskError as e:
            raise SystemExit(f"accuracy_vs_cost.py: error: {e} (--resume runs the rest)"
                             ) from None
    else:
        for j in todo:
            print(f"{j['scene']}: {j['study']}", flush=True)
            finished(j, _study_job(dict(j, cfg=cfg)))
    for study in ("forward", "gradients"):
        result[study] = [done[study, n] for n in args.scenes]
    result["seconds"] = time.perf_counter() - t0
    print_tables(result)
    save_study(out, "accuracy_vs_cost", result, None if args.no_plot else plot)
    return result


if __name__ == "__main__":
    main()
