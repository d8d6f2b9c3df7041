"""diffcloth beside NVIDIA Newton's cloth solvers (semi-implicit, XPBD, Style3D, VBD) on the CPU.

Scenes (a 1 m square cloth, :func:`diffcloth.grid`'s mesh, frames of 0.02 s, g = 9.8 m/s^2,
no damping, no self-contact): ``hanging``, the flat cloth (z = 0) held by two adjacent corners
swings down, N x N cells for each ``--sizes``; ``sphere``, a 32x32 cloth 5 cm above a sphere of
radius 0.25 m falls onto it (diffcloth: continuous collisions and proximity against a 16x32
UV-sphere mesh; Newton: soft contacts with an analytic sphere; friction 0.3); ``gradient``, the
hanging cloth ``--grad-frames`` frames forward on the tape and the backward of ``|x_T|^2`` to
the initial velocities, diffcloth against Newton's semi-implicit solver under ``wp.Tape``.

diffcloth takes one implicit step per frame. Each peer runs at its fewest stable substeps per
frame: ``--scan-frames`` frames are simulated for each count on ``SUBSTEPS`` in turn and the
first stable count is kept (the iterative solvers at 10 iterations per substep). A run is stable
when every frame (1) stays finite, (2) has no edge (but those at a pin, where the point load's
stress is singular) longer than its rest length times ``STRETCH_BOUND``, or ``STRETCH_MARGIN``
times the largest stretch of diffcloth's own run where that is more, and (3) its kinetic plus
gravitational energy (from the start, at rest) stays under ``ENERGY_TOL`` m g L (mass m, L = 1
m): elastic energy is never negative and nothing drives the cloth, so a gain is the integrator's.

Material: diffcloth's preset ``PRESET`` (a Wang 2011 fabric: areal density, 6x4 stretching
table c11 c12 c22 c33 in N/m, 3x5 bending table in N m). diffcloth's membrane energy per area is
``c11 G00^2 + 2 c12 G00 G11 + c22 G11^2 + c33 G01^2`` (G the Green strain), from the table's
zero-strain row (this fabric stays within 10% of it up to strain 1/6 along warp and weft); the
hinge energy is ``ke l^2 / (8 (aA + aB)) theta^2`` with ``ke`` the bending table at curvature 0.
Each peer gets the same density and the stiffness that gives the same small-strain energy:

* isotropic membranes (semi-implicit, VBD): the 2-D Lame pair (mu, lambda) fitted by least
  squares to (c11, c22, 2 c12, c33) = (mu + lambda/2, mu + lambda/2, lambda, 2 mu), lambda >= 0;
  Young's modulus times thickness ``E h = 4 mu (mu + lambda) / (2 mu + lambda)`` and Poisson's
  ratio ``lambda / (2 mu + lambda)`` recorded. VBD's stable neo-Hookean takes the Lame pair
  (tri_ke = mu, tri_ka = lambda); the semi-implicit one's area term is lambda_NH = lambda + mu;
* XPBD (springs on the mesh edges): warp and weft springs ``2 c - c33/2``, diagonal springs
  ``c33`` (the spring lattice's small-strain energy on this grid);
* Style3D (anisotropic, Baraff-Witkin): ``(2 c11, 2 c22, c33 / 2)``; its bending per direction
  from the table's rows (0, 45, 90 degrees) as ``ke / 12`` (Bergou's quadratic energy);
* hinge stiffness per edge from the solver's own energy: semi-implicit
  ``ke_dc l / (4 S^2)``, XPBD ``ke_dc l^2 / (4 S^2)``, VBD ``ke_dc l / (4 S)`` (S = aA + aB).

Pins: diffcloth's handles (springs of 1e3 N/m), Newton's massless particles. Warp runs its CPU
kernels on one thread; ``--threads`` sets torch's for diffcloth. Prints a table, writes
``results/bench_peers.json``; without Newton (``pip install ".[bench]"``) diffcloth runs alone.

    python benchmarks/bench_peers.py [--sizes 16 32 64] [--frames 20] [--peers vbd] [--quick]
    python benchmarks/bench_peers.py --merge RUN1/bench_peers.json RUN2/... --out OUT

``--merge`` joins runs (say, the large sizes of one peer run apart) into one JSON whose
``runs`` lists each run's command and machine, and whose rows name their run.
"""

import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

import diffcloth as dc
from diffcloth import obstacles, runinfo
from diffcloth.mesh import grid_corners

try:  # the peers: pip install ".[bench]"
    import newton
    import warp as wp
except ImportError as e:
    newton = wp = None
    MISSING = f"{e.name} is not installed (pip install '.[bench]')"

RESULTS = Path(__file__).resolve().parents[1] / "results"
PRESET = "royal-target"
FRAME_DT, GRAVITY, ITERATIONS = 0.02, 9.8, 10
STRETCH_BOUND, STRETCH_MARGIN, ENERGY_TOL = 1.15, 1.05, 0.01
SUBSTEPS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, 1024)
PEERS = ("semi_implicit", "xpbd", "style3d", "vbd")
SPHERE_RADIUS, SPHERE_N, CLOTH_Z = 0.25, 32, 0.30
CRITERION = (f"finite; no edge (but at the pins) over max({STRETCH_BOUND}, {STRETCH_MARGIN} x "
             "diffcloth's largest) x its rest length; kinetic + gravitational energy relative to "
             f"the start at most {ENERGY_TOL} m g L (L = 1 m) in every frame")


def membrane_fit(stretching) -> dict:
    """The isotropic membrane closest to the zero-strain row of ``stretching`` ((6, 4), N/m):
    least squares of (c11, c22, 2 c12, c33) by (mu + lambda/2, mu + lambda/2, lambda, 2 mu),
    lambda >= 0. Returns mu, lambda (N/m), ``E_h`` (Young's modulus times thickness, N/m) and
    ``poisson``."""
    c11, c12, c22, c33 = (float(c) for c in np.asarray(stretching, dtype=float)[0])
    basis = np.array([[1.0, 0.5], [1.0, 0.5], [0.0, 1.0], [2.0, 0.0]])
    target = np.array([c11, c22, 2.0 * c12, c33])
    mu, lam = np.linalg.lstsq(basis, target, rcond=None)[0]
    if lam < 0.0:  # the best fit with lambda = 0
        lam, mu = 0.0, float(basis[:, 0] @ target / (basis[:, 0] @ basis[:, 0]))
    if mu <= 0.0:
        raise ValueError(f"stretching table gives no positive shear modulus (mu = {mu:.3g})")
    e_h = 4.0 * mu * (mu + lam) / (2.0 * mu + lam)
    return {"mu": float(mu), "lambda": float(lam), "E_h": float(e_h),
            "poisson": float(lam / (2.0 * mu + lam))}


def hinge_stiffness(solver: str, ke: float, length: float, area_sum: float) -> float:
    """A peer's edge_ke giving diffcloth's small-angle hinge energy ke l^2 / (8 S) theta^2 for
    a hinge of rest length ``length`` and rest areas ``area_sum`` (S = aA + aB, equal halves)."""
    if solver == "semi_implicit":  # f = -ke l theta |n| grad(theta): E = ke l (S/2) theta^2
        return ke * length / (4.0 * area_sum ** 2)
    if solver == "xpbd":  # constraint theta with gradient |n| grad(theta): E = ke (S/2) theta^2
        return ke * length ** 2 / (4.0 * area_sum ** 2)
    if solver == "vbd":  # E = ke l / 2 theta^2
        return ke * length / (4.0 * area_sum)
    raise ValueError(f"no hinge conversion for solver {solver!r}")


def peer_parameters(material: dc.Material) -> dict:
    """Each peer's material parameters from diffcloth's ``material`` (see the docstring)."""
    s = material.effective_stretching().detach().numpy()
    c11, c12, c22, c33 = (float(c) for c in s[0])
    fit = membrane_fit(s)
    ke = [float(b) for b in material.effective_bending().detach()[:, 0]]  # 0, 45, 90 degrees
    axis = [max(2.0 * c - c33 / 2.0, 0.1 * c) for c in (c11, c22)]
    return {
        "density": float(material.effective_density()),
        "table_row0": {"c11": c11, "c12": c12, "c22": c22, "c33": c33},
        "isotropic_fit": fit,
        "bending_ke_0_45_90": ke, "bending_ke": float(np.mean(ke)),
        "semi_implicit": {"tri_ke": fit["mu"], "tri_ka": fit["lambda"] + fit["mu"]},
        "vbd": {"tri_ke": fit["mu"], "tri_ka": fit["lambda"]},
        "xpbd": {"spring_ke_warp": axis[0], "spring_ke_weft": axis[1], "spring_ke_diagonal": c33},
        "style3d": {"tri_aniso_ke": [2.0 * c11, 2.0 * c22, c33 / 2.0],
                    # edge_ke = a0 sin^12 + a1 cos^12 + a2 4 sin^2 cos^2 of the edge's angle
                    "edge_aniso_ke": [ke[2] / 12.0, ke[0] / 12.0,
                                      ke[1] / 12.0 - (ke[0] + ke[2]) / (12.0 * 64.0)]},
    }


def material() -> dc.Material:
    return dc.Material.preset(PRESET)


def hanging_scene(n: int) -> dc.Scene:
    c = grid_corners(n, n)
    return dc.Scene(cloths=[dc.Cloth(dc.grid(n, n, size=1.0), material())],
                    handles=[dc.Handle([c["top_left"], c["top_right"]])],
                    gravity=[0.0, 0.0, -GRAVITY], frame_time=FRAME_DT, frame_steps=1,
                    disable=["collisions"])


def sphere_scene(n: int) -> dc.Scene:
    mesh = obstacles.uv_sphere(radius=SPHERE_RADIUS, rings=16, segments=32)
    cloth = dc.Cloth(dc.grid(n, n, size=1.0, origin=(-0.5, -0.5, CLOTH_Z)), material())
    return dc.Scene(cloths=[cloth], obstacles=[dc.Obstacle(dc.Mesh(*mesh))],
                    gravity=[0.0, 0.0, -GRAVITY], frame_time=FRAME_DT, frame_steps=1,
                    self_collision=False, proximity=True, obstacle_friction=0.3)


def area(p, q, r):
    """Areas of the triangles with 2-D corners ``p``, ``q``, ``r`` (arrays ``(..., 2)``)."""
    a, b = np.asarray(q) - p, np.asarray(r) - p
    return 0.5 * np.abs(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])


class Checker:
    """The stability criterion's three tests on one frame's positions and velocities."""

    def __init__(self, x0, edges, masses, bound: float = STRETCH_BOUND, pinned=()):
        x0, self.bound, self.edges = np.asarray(x0, dtype=float), bound, np.asarray(edges)
        self.edges = self.edges[~np.isin(self.edges, list(pinned)).any(1)]
        self.m, self.z0, self.rest = np.asarray(masses, dtype=float), x0[:, 2], self._lengths(x0)
        self.mgl = float(self.m.sum()) * GRAVITY  # L = 1 m
        self.max_stretch, self.max_energy, self.ok = 1.0, -math.inf, True

    def _lengths(self, x):
        return np.linalg.norm(x[self.edges[:, 0]] - x[self.edges[:, 1]], axis=1)

    def __call__(self, x, v) -> bool:
        x, v = np.asarray(x, dtype=float), np.asarray(v, dtype=float)
        if not (np.isfinite(x).all() and np.isfinite(v).all()):
            self.ok = False
            return self.ok
        stretch = float((self._lengths(x) / self.rest).max())
        energy = float(0.5 * self.m @ (v * v).sum(1) + GRAVITY * self.m @ (x[:, 2] - self.z0))
        self.max_stretch = max(self.max_stretch, stretch)
        self.max_energy = max(self.max_energy, energy / self.mgl)
        self.ok = bool(self.ok and stretch <= self.bound and energy <= ENERGY_TOL * self.mgl)
        return self.ok

    def summary(self) -> dict:
        return {"stable": self.ok, "max_stretch": self.max_stretch, "max_energy_over_mgL":
                self.max_energy}


def diffcloth_forward(scene: dc.Scene, frames: int, repeats: int) -> dict:
    sim, cloth = dc.Simulator(scene), scene.cloths[0]
    uv, f = cloth.mesh.uv.numpy(), cloth.mesh.faces.numpy()
    masses = np.zeros(sim.num_vertices)
    for k in range(3):  # lumped, a third of each face to each corner
        np.add.at(masses, f[:, k], area(uv[f[:, 0]], uv[f[:, 1]], uv[f[:, 2]])
                  * float(cloth.material.effective_density()) / 3.0)
    times = []
    with torch.no_grad():
        for _ in range(repeats):
            state = sim.reset()
            pins = [i for h in scene.handles for i in h.nodes]
            check = Checker(state.x.numpy(), cloth.mesh.edges.numpy(), masses, math.inf, pins)
            for _ in range(frames):
                t0 = time.perf_counter()
                state = sim.step(state)
                times.append(time.perf_counter() - t0)
                check(state.x.numpy(), state.v.numpy())
    return {"solver": "diffcloth", "substeps": 1, "median_ms": 1e3 * statistics.median(times),
            "mean_z_end": float(state.x[:, 2].mean()), **check.summary()}


def diffcloth_gradient(n: int, frames: int, repeats: int) -> dict:
    sim, times = dc.Simulator(hanging_scene(n)), []
    for _ in range(repeats):
        s0 = sim.reset()
        v0 = s0.v.clone().requires_grad_()
        t0 = time.perf_counter()
        traj = sim.rollout(frames, state=dc.State(x=s0.x, v=v0, time=s0.time))
        traj[-1].square().sum().backward()
        times.append((time.perf_counter() - t0) / frames)
    return {"solver": "diffcloth", "substeps": 1, "median_ms": 1e3 * statistics.median(times),
            "gradient_norm": float(v0.grad.norm())}


if wp is not None:
    @wp.kernel
    def square_sum(q: wp.array(dtype=wp.vec3), loss: wp.array(dtype=float)):
        i = wp.tid()
        wp.atomic_add(loss, 0, wp.dot(q[i], q[i]))


def available_peers() -> str | None:
    """None when newton and warp import, else the reason they do not."""
    return None if newton is not None else MISSING


def newton_model(solver: str, scene: str, n: int, params: dict, requires_grad: bool = False):
    """Newton's model of ``scene`` (hanging or sphere) for ``solver``, diffcloth's mesh."""
    mesh = (hanging_scene(n) if scene != "sphere" else sphere_scene(n)).cloths[0].mesh
    x, faces, uv = mesh.vertices.numpy(), mesh.faces.numpy(), mesh.uv.numpy()
    builder = newton.ModelBuilder(gravity=(0.0, 0.0, -GRAVITY))
    common = {"pos": wp.vec3(0.0, 0.0, 0.0), "rot": wp.quat_identity(), "vel": wp.vec3(0.0),
              "vertices": [wp.vec3(*p) for p in x], "indices": faces.reshape(-1).tolist(),
              "density": params["density"], "tri_kd": 0.0, "edge_kd": 0.0,
              "particle_radius": 0.005}
    if solver == "style3d":
        newton.solvers.SolverStyle3D.register_custom_attributes(builder)
        p = {k: wp.vec3(*v) for k, v in params["style3d"].items()}
        newton.solvers.style3d.add_cloth_mesh(
            builder, panel_verts=[wp.vec2(*q) for q in uv],
            panel_indices=faces.reshape(-1).tolist(), **p, **common)
    else:
        p = params.get(solver, {})
        builder.add_cloth_mesh(scale=1.0, tri_ke=p.get("tri_ke", 0.0),
                               tri_ka=p.get("tri_ka", 0.0), edge_ke=0.0, **common)
        for e, (i, j, k, m) in enumerate(builder.edge_indices):
            if i < 0 or j < 0:
                continue
            s = float(area(uv[i], uv[k], uv[m]) + area(uv[j], uv[k], uv[m]))
            length = float(np.linalg.norm(uv[k] - uv[m]))
            builder.edge_bending_properties[e] = (
                hinge_stiffness(solver, params["bending_ke"], length, s), 0.0)
        if solver == "xpbd":
            for i, j in mesh.edges.numpy():
                du, dv = np.abs(uv[i] - uv[j])
                kind = "diagonal" if du > 1e-12 and dv > 1e-12 else "warp" if du > 0 else "weft"
                builder.add_spring(int(i), int(j), params["xpbd"][f"spring_ke_{kind}"], 0.0,
                                   control=0.0)
    if scene != "sphere":
        for corner in ("top_left", "top_right"):
            builder.particle_mass[grid_corners(n, n)[corner]] = 0.0
    else:
        builder.add_shape_sphere(-1, radius=SPHERE_RADIUS,
                                 cfg=newton.ModelBuilder.ShapeConfig(mu=0.3))
    if solver == "vbd":
        builder.color(include_bending=True)
    model = builder.finalize(device="cpu", requires_grad=requires_grad)
    model.soft_contact_mu = 0.3
    # no self-contact in any solver (diffcloth's is off in these scenes too)
    model.particle_grid, model.particle_max_radius = None, 0.0
    return model, mesh


def newton_solver(solver: str, model):
    if solver == "semi_implicit":
        return newton.solvers.SolverSemiImplicit(model, enable_tri_contact=False)
    if solver == "xpbd":
        return newton.solvers.SolverXPBD(model, iterations=ITERATIONS)
    if solver == "vbd":
        return newton.solvers.SolverVBD(model, iterations=ITERATIONS)
    cfg = newton.solvers.SolverStyle3D.Config(iterations=ITERATIONS)
    return newton.solvers.SolverStyle3D(model, config=cfg)


class NewtonRun:
    """One Newton cloth at ``substeps`` per frame (the last model built is reused by the next)."""

    models = {}

    def __init__(self, solver: str, scene: str, n: int, params: dict, substeps: int):
        if (solver, scene, n) not in self.models:
            self.models.clear()
            self.models[solver, scene, n] = newton_model(solver, scene, n, params)
        self.model, self.mesh = self.models[solver, scene, n]
        self.solver = newton_solver(solver, self.model)
        if solver == "style3d" and scene != "sphere":
            self.solver.collision = None  # its contact handling, as diffcloth's, off here
        self.substeps, self.dt = substeps, FRAME_DT / substeps
        self.a, self.b, self.control = self.model.state(), self.model.state(), self.model.control()
        self.pipeline = newton.CollisionPipeline(self.model) if scene == "sphere" else None
        self.contacts = self.pipeline.contacts() if self.pipeline else None
        self.graph, self.use_graph = None, solver != "style3d"

    def _substeps(self):
        a = self.a
        for _ in range(self.substeps):
            self.a.clear_forces()
            if self.pipeline is not None:
                self.pipeline.collide(self.a, self.contacts)
            self.solver.step(self.a, self.b, self.control, self.contacts, self.dt)
            self.a, self.b = self.b, self.a
        if self.a is not a:  # an odd count: the frame ends in the state it began in
            wp.copy(a.particle_q, self.a.particle_q)
            wp.copy(a.particle_qd, self.a.particle_qd)
            self.a, self.b = self.b, self.a

    def frame(self):
        """One frame: its launches recorded once as a CPU graph and replayed (Style3D's host
        calls cannot be recorded: launched one by one)."""
        if self.graph is None and self.use_graph:
            try:
                with wp.ScopedCapture(device="cpu") as capture:
                    self._substeps()
                self.graph = capture.graph
            except Exception:  # noqa: BLE001 - a solver whose step cannot be recorded
                self.use_graph = False
        wp.capture_launch(self.graph) if self.graph is not None else self._substeps()
        wp.synchronize()

    def xv(self):
        return self.a.particle_q.numpy(), self.a.particle_qd.numpy()

    def checker(self, bound: float) -> Checker:  # pinned: the massless particles
        m = self.model.particle_mass.numpy()
        return Checker(self.xv()[0], self.mesh.edges.numpy(), m, bound, np.flatnonzero(m == 0))


def scan(solver, scene, n, params, frames, bound) -> tuple[int | None, list]:
    """The fewest substeps on SUBSTEPS whose run of ``frames`` frames is stable, and the tries."""
    tries = []
    for k in SUBSTEPS:
        run = NewtonRun(solver, scene, n, params, k)
        check = run.checker(bound)
        for _ in range(frames):
            run.frame()
            if not check(*run.xv()):
                break
        tries.append({"substeps": k, **check.summary()})
        if check.ok:
            return k, tries
    return None, tries


def newton_forward(solver, scene, n, params, substeps, frames, repeats, bound) -> dict:
    times = []
    for _ in range(repeats):
        run = NewtonRun(solver, scene, n, params, substeps)
        check = run.checker(bound)
        for _ in range(frames):
            t0 = time.perf_counter()
            run.frame()
            times.append(time.perf_counter() - t0)
            check(*run.xv())
    return {"solver": solver, "substeps": substeps,
            "iterations": None if solver == "semi_implicit" else ITERATIONS,
            "median_ms": 1e3 * statistics.median(times), "cpu_graph": run.graph is not None,
            "mean_z_end": float(run.xv()[0][:, 2].mean()), **check.summary()}


def newton_gradient(n, params, substeps, frames, repeats) -> dict:
    """Semi-implicit under wp.Tape: |x_T|^2 and its gradient to the initial velocities."""
    model, _ = newton_model("semi_implicit", "hanging", n, params, requires_grad=True)
    solver = newton_solver("semi_implicit", model)
    control, dt, times = model.control(), FRAME_DT / substeps, []
    for _ in range(repeats):
        states = [model.state(requires_grad=True) for _ in range(frames * substeps + 1)]
        loss = wp.zeros(1, dtype=float, requires_grad=True)
        tape = wp.Tape()
        t0 = time.perf_counter()
        with tape:
            for i in range(frames * substeps):
                solver.step(states[i], states[i + 1], control, None, dt)
            wp.launch(square_sum, dim=model.particle_count, inputs=[states[-1].particle_q],
                      outputs=[loss])
        tape.backward(loss)
        wp.synchronize()
        times.append((time.perf_counter() - t0) / frames)
    grad = states[0].particle_qd.grad.numpy()
    return {"solver": "semi_implicit", "substeps": substeps, "gradient_norm": float(
        np.linalg.norm(grad)), "median_ms": 1e3 * statistics.median(times)}


def diffcloth_row(scene, n, make, args) -> dict:
    """diffcloth's forward on the scene, with the stretch bound its peers are held to."""
    row = {"scene": scene, "mesh": f"{n}x{n}",
           **diffcloth_forward(make(n), args.frames, args.repeats)}
    row["peer_stretch_bound"] = max(STRETCH_BOUND, STRETCH_MARGIN * row["max_stretch"])
    return row


def peer_rows(args, params, scene, n, rows, scans, bound):
    for solver in args.peers:
        key = f"{scene}/{n}x{n}/{solver}"
        substeps, tries = scan(solver, scene, n, params, args.scan_frames, bound)
        scans[key] = {"chosen": substeps, "stretch_bound": bound, "tries": tries}
        if substeps is None:
            print(f"{key}: no stable substep count up to {SUBSTEPS[-1]}, not timed", flush=True)
            continue
        rows.append({"scene": scene, "mesh": f"{n}x{n}",
                     **newton_forward(solver, scene, n, params, substeps, args.frames,
                                      args.repeats, bound)})
        show(rows[-1])


def show(r: dict) -> None:
    steps = str(r["substeps"]) + (f"x{r['iterations']}" if r.get("iterations") else "")
    extra = (f"{r['max_stretch']:9.3f} {r['max_energy_over_mgL']:9.4f} {r['mean_z_end']:8.3f}"
             if "max_stretch" in r else f"   |grad| {r['gradient_norm']:.4g}")
    print(f"{r['scene']:>9} {r['mesh']:>6} {r['solver']:>14} {steps:>7} {r['median_ms']:10.2f} "
          f"{extra}", flush=True)


# The fields of a run's JSON that are the same in the runs that --merge joins
SHARED = ("threads", "peer_versions", "warp_device", "scan_frames", "frame_dt", "preset",
          "material", "material_derivation", "stability_criterion", "stretch_bound",
          "stretch_margin", "energy_tolerance", "substep_ladder", "iterations", "skipped")


def merge(paths: list[Path]) -> dict:
    """Runs of this script joined into one JSON: each run's command, machine (its load),
    frames and repeats in ``runs``, its rows, gradients and scans marked with its index there.
    The runs must share the material and the settings (``SHARED``)."""
    datas = [json.loads(Path(f).read_text(encoding="utf-8")) for f in paths]
    for f, d in zip(paths, datas, strict=True):
        if "runs" in d or "rows" not in d:
            raise ValueError(f"{f}: not the JSON of one run of bench_peers.py")
        differ = [k for k in SHARED if k != "skipped" and d.get(k) != datas[0].get(k)]
        if differ:
            raise ValueError(f"{f}: its {', '.join(differ)} differ from {paths[0]}'s")
    merged = {"note": "runs of benchmarks/bench_peers.py merged (--merge): each row's run "
                      "indexes runs",
              "runs": [{"command": d.get("command"), "machine": d["machine"],
                        "frames": d["frames"], "repeats": d["repeats"]} for d in datas],
              **{k: datas[0].get(k) for k in SHARED}, "rows": [], "gradient": [], "scans": {}}
    merged["skipped"] = {k: v for d in datas for k, v in d.get("skipped", {}).items()}
    for i, d in enumerate(datas):
        merged["rows"] += [{**r, "run": i} for r in d["rows"]]
        merged["gradient"] += [{**r, "run": i} for r in d["gradient"]]
        for key, scan in d["scans"].items():
            merged["scans"].setdefault(key, {**scan, "run": i})
    return merged


def main(argv=None):
    ap, pos = runinfo.ArgumentParser(description=__doc__.split("\n\n")[0]), runinfo.positive_int
    ap.add_argument("--sizes", type=pos, nargs="+", default=[16, 32, 64])
    ap.add_argument("--frames", type=pos, default=20, help="timed frames per repeat")
    ap.add_argument("--repeats", type=pos, default=3)
    ap.add_argument("--threads", type=pos, default=1, help="torch threads (diffcloth)")
    ap.add_argument("--peers", nargs="*", choices=PEERS, default=list(PEERS))
    ap.add_argument("--scan-frames", type=pos, default=25, help="per scan run")
    ap.add_argument("--grad-frames", type=pos, default=10)
    ap.add_argument("--grad-sizes", type=pos, nargs="*", default=[16, 32])
    ap.add_argument("--sphere-size", type=pos, default=SPHERE_N)
    ap.add_argument("--no-sphere", action="store_true", help="leave out the sphere drape")
    ap.add_argument("--out", type=Path, default=None, help="results folder (default results/)")
    ap.add_argument("--quick", action="store_true",
                    help="4x4 cloths, 2 frames, 1 repeat, 2 scan frames (a smoke test)")
    ap.add_argument("--merge", type=Path, nargs="+", metavar="JSON", default=None,
                    help="run nothing: join these runs' bench_peers.json into OUT's")
    args = ap.parse_args(argv)
    if args.merge:
        out = runinfo.script_output_dir(args.out or RESULTS)
        try:
            merged = merge(args.merge)
        except (OSError, ValueError) as e:
            ap.error(str(e))
        runinfo.save_json(out / "bench_peers.json", merged)
        print(f"merged {len(args.merge)} runs into {out / 'bench_peers.json'}")
        return
    command = " ".join(["python benchmarks/bench_peers.py",
                        *(sys.argv[1:] if argv is None else argv)])
    if args.quick:
        args.sizes, args.grad_sizes, args.sphere_size = [4], [4], 4
        args.frames, args.repeats, args.scan_frames, args.grad_frames = 2, 1, 2, 2
    out = runinfo.script_output_dir(args.out or RESULTS)
    torch.set_num_threads(args.threads)
    params = peer_parameters(material())
    missing = available_peers() if args.peers else None
    if missing:
        print(f"skipping {', '.join(args.peers)}: {missing}")
    skipped = {p: missing for p in args.peers} if missing else {}
    peers = args.peers = [] if missing else args.peers
    versions = {"newton": newton.__version__, "warp": wp.config.version} if peers else {}
    if peers:
        wp.set_device("cpu")
    rows, grads, scans = [], [], {}
    print(f"{'scene':>9} {'mesh':>6} {'solver':>14} {'steps':>7} {'ms/frame':>10} "
          f"{'stretch':>9} {'E/mgL':>9} {'mean z':>8}")

    def save():
        runinfo.save_json(out / "bench_peers.json", {
            "command": command, "machine": runinfo.machine_info(), "threads": args.threads,
            "peer_versions": versions,
            "warp_device": "cpu (one thread)" if peers else None,
            "frames": args.frames, "repeats": args.repeats, "scan_frames": args.scan_frames,
            "frame_dt": FRAME_DT, "preset": PRESET, "material": params,
            "material_derivation": __doc__.split("Material: ")[1].split("\n\nPins")[0],
            "stability_criterion": CRITERION, "stretch_bound": STRETCH_BOUND,
            "stretch_margin": STRETCH_MARGIN, "energy_tolerance": ENERGY_TOL,
            "substep_ladder": list(SUBSTEPS), "iterations": ITERATIONS, "skipped": skipped,
            "rows": rows, "gradient": grads, "scans": scans})

    cases = [("hanging", n, hanging_scene) for n in args.sizes]
    if not args.no_sphere:
        cases.append(("sphere", args.sphere_size, sphere_scene))
    for scene, n, make in cases:
        rows.append(diffcloth_row(scene, n, make, args))
        show(rows[-1])
        peer_rows(args, params, scene, n, rows, scans, rows[-1]["peer_stretch_bound"])
        save()
    for n in args.grad_sizes:
        grads.append({"scene": "gradient", "mesh": f"{n}x{n}",
                      **diffcloth_gradient(n, args.grad_frames, args.repeats)})
        show(grads[-1])
        if "semi_implicit" in peers:
            k = scans.get(f"hanging/{n}x{n}/semi_implicit", {}).get("chosen")
            if k is None:  # the hanging scene's scan found none or did not run
                print(f"gradient {n}x{n}: no stable semi-implicit substep count from --sizes")
            else:
                grads.append({"scene": "gradient", "mesh": f"{n}x{n}",
                              **newton_gradient(n, params, k, args.grad_frames, args.repeats)})
                show(grads[-1])
        save()
    print(f"wrote {out / 'bench_peers.json'}")


if __name__ == "__main__":
    main()
