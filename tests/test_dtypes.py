"""float32 inputs (computed in float64, results and gradients in the caller's dtype), integer
tensors and tensors on another device rejected by name, and the cloth layer inside
torch.compile-d models."""

import pytest
import torch

import diffcloth as dc
from diffcloth import Cloth, Control, Handle, Material, Obstacle, Scene, Simulator, State
from diffcloth.builtin_scenes import wind_scene
from diffcloth.estimation import mean_material
from diffcloth.mesh import grid
from diffcloth.nn import ClothRollout

D, F = torch.float64, torch.float32
STEPS = 4


def hanging():
    """A 3x3-cell cloth held at two corners, in wind, no collisions."""
    return Scene(cloths=[Cloth(grid(3, 3, size=0.5, plane="xz"),
                               Material.preset("gray-interlock"))],
                 handles=[Handle(nodes=[12, 15])], wind=dc.Wind(velocity=[0.0, 3.0, 0.0]),
                 disable=["collisions"], frame_time=0.02, frame_steps=1)


def on_floor():
    """A cloth just above a square floor that the controls can move."""
    floor = grid(1, 1, size=2.0, origin=(-1.0, -1.0, -0.05))
    return Scene(cloths=[Cloth(grid(2, 2, size=0.4, origin=(-0.2, -0.2, 0.0)),
                               Material.preset("white-swim-solid"))],
                 obstacles=[Obstacle(floor)], frame_time=0.01, frame_steps=1)


def forces(sim, dtype, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return 0.01 * torch.randn(STEPS, sim.num_vertices, 3, generator=gen, dtype=D).to(dtype)


def test_rollout_with_float32_controls_is_float64_inside():
    sim = Simulator(hanging())
    u64 = forces(sim, D)
    u32 = u64.float()  # the float32 values, as float64 below
    X32 = sim.rollout(STEPS, controls=u32)
    assert X32.dtype == F and sim.last_state.x.dtype == F
    X64 = sim.rollout(STEPS, controls=u32.double())
    # the same float64 computation, rounded once at the end (not at every step)
    assert torch.equal(X32, X64.float())
    assert sim.rollout(STEPS, controls=u64).dtype == D
    # a list of per-step controls, and a float32 initial state
    s0 = sim.reset()
    state32 = State(x=s0.x.float(), v=s0.v.float())
    X_list = sim.rollout(STEPS, state=state32, controls=[Control(external_force=f) for f in u32])
    assert X_list.dtype == F
    assert torch.allclose(X_list.double(), X64, rtol=0, atol=1e-6)


def test_float32_gradient_matches_float64_finite_differences():
    """d loss / d controls in float32 against central differences of the same loss computed
    in float64, along a random direction; float32 tolerance."""
    sim = Simulator(hanging())
    gen = torch.Generator().manual_seed(1)
    weights = torch.randn(STEPS + 1, sim.num_vertices, 3, generator=gen, dtype=D)

    def loss(u):
        X = sim.rollout(STEPS, controls=u)
        return (weights.to(u.dtype) * X).sum()

    u = forces(sim, F).requires_grad_(True)
    value = loss(u)
    value.backward()
    assert value.dtype == F and u.grad.dtype == F
    direction = torch.randn(u.shape, generator=gen, dtype=D)
    analytic = float((u.grad.double() * direction).sum())
    u64, eps = u.detach().double(), 1e-6
    with torch.no_grad():
        fd = float(loss(u64 + eps * direction) - loss(u64 - eps * direction)) / (2 * eps)
    assert abs(analytic - fd) <= 1e-4 * abs(fd), (analytic, fd)


def test_step_takes_float32_state_and_controls():
    sim = Simulator(on_floor())
    s64 = sim.reset()
    s32 = State(x=s64.x.float(), v=s64.v.float(), obstacle_x=s64.obstacle_x.float())
    # the floor rises through the cloth's plane in the step: impacts lift the cloth
    lift = sim.obstacle_positions(0.0) + torch.tensor([0.0, 0.0, 0.06], dtype=D)
    lift32 = lift.float().requires_grad_(True)
    push = torch.full((sim.num_vertices, 3), 0.1, dtype=F, requires_grad=True)
    new = sim.step(s32, Control(external_force=push, obstacle_positions=lift32))
    assert new.x.dtype == new.v.dtype == new.obstacle_x.dtype == F
    ref = sim.step(s64, Control(external_force=push.detach().double(),
                                obstacle_positions=lift32.detach().double()))
    assert ref.x.dtype == D and new.status.impacts == ref.status.impacts > 0
    assert torch.allclose(new.x.double(), ref.x, rtol=0, atol=1e-6)
    new.x[:, 2].sum().backward()
    assert push.grad.dtype == lift32.grad.dtype == F
    assert float(lift32.grad[:, 2].sum()) > 0  # the floor lifts the cloth
    # a float32 control with a float64 state: promoted to float64
    assert sim.step(s64, push.detach()).x.dtype == D


def test_float32_handle_targets_and_parameters():
    sim = Simulator(hanging())
    state = sim.reset()
    targets = (sim.handle_targets(0.0) + 0.01).float().requires_grad_(True)
    gravity = torch.tensor([0.0, 0.0, -9.8], dtype=F, requires_grad=True)
    params = sim.parameters().replace(gravity=gravity)
    new = sim.step(state, Control(handle_targets=targets), params=params)
    assert new.x.dtype == D  # the state and the control decide; parameters are converted
    new.x[:, 2].sum().backward()
    assert targets.grad.dtype == gravity.grad.dtype == F
    assert float(targets.grad[:, 2].sum()) > 0 and float(gravity.grad[2]) > 0


@pytest.mark.parametrize("bad, error, text", [
    (lambda sim, s: sim.step(s, torch.zeros(sim.num_vertices, 3, dtype=torch.int64)),
     TypeError, "external_force must be a floating-point tensor (float64, or float32 converted "
                "to float64), got int64"),
    (lambda sim, s: sim.step(s, Control(handle_targets=torch.zeros(2, 3, dtype=torch.int32))),
     TypeError, "handle_targets must be a floating-point tensor"),
    (lambda sim, s: sim.step(State(x=s.x.long(), v=s.v)), TypeError,
     "state.x must be a floating-point tensor"),
    (lambda sim, s: sim.rollout(1, controls=torch.zeros(1, sim.num_vertices, 3,
                                                         dtype=torch.bool)),
     TypeError, "external_force must be a floating-point tensor"),
    (lambda sim, s: sim.step(s, params=sim.parameters().replace(
        gravity=torch.tensor([0, 0, -10]))), TypeError,
     "params.gravity must be a floating-point tensor"),
    (lambda sim, s: sim.step(s, torch.zeros(sim.num_vertices, 3, dtype=torch.complex64)),
     TypeError, "got complex64"),
    (lambda sim, s: sim.step(s, torch.zeros(sim.num_vertices, 3, dtype=F, device="meta")),
     ValueError, "external_force must be a CPU tensor, got a tensor on meta"),
    (lambda sim, s: sim.step(State(x=s.x.to("meta"), v=s.v)), ValueError,
     "state.x must be a CPU tensor, got a tensor on meta"),
    (lambda sim, s: sim.step(s, params=sim.parameters().replace(
        gravity=torch.zeros(3, dtype=F, device="meta"))), ValueError,
     "params.gravity must be a CPU tensor, got a tensor on meta"),
    (lambda sim, s: sim.step(s, torch.zeros(sim.num_vertices + 1, 3, dtype=F)), ValueError,
     "external_force must have shape (16, 3), got (17, 3)"),
])
def test_wrong_dtypes_and_devices_are_named(bad, error, text):
    sim = Simulator(hanging())
    with pytest.raises(error) as info:
        bad(sim, sim.reset())
    assert text in str(info.value)


# --- the cloth layer --------------------------------------------------------------------------

def layer():
    return ClothRollout(wind_scene(mean_material(), resolution=3))


def test_cloth_rollout_in_a_float32_model():
    """A float32 network predicts the material and the forces: the trajectory comes back in
    float32 and equals the float64 rollout of the same inputs rounded once; the network's
    gradients are float32 and those of the float64 computation."""
    torch.manual_seed(0)
    model = layer()
    mat = model.scene.cloths[0].material
    n = model.simulator.num_vertices
    net = torch.nn.Linear(2, 1 + 24 + 15 + 3)
    assert net.weight.dtype == F

    def run(net, dtype):
        out = 0.1 * net(torch.ones(2, dtype=dtype))
        X = model(density=mat.density.to(dtype) * out[0].exp(),
                  stretching=mat.stretching.to(dtype) * out[1:25].reshape(6, 4).exp(),
                  bending=mat.bending.to(dtype) * out[25:40].reshape(3, 5).exp(),
                  forces=out[40:].expand(n, 3), num_steps=STEPS)
        return X, X[-1, :, 1].mean()

    X32, loss32 = run(net, F)
    assert X32.dtype == F and loss32.dtype == F
    loss32.backward()
    net64 = torch.nn.Linear(2, 43).double()
    net64.load_state_dict({k: v.double() for k, v in net.state_dict().items()})
    X64, loss64 = run(net64, D)
    loss64.backward()
    assert torch.allclose(X32.double(), X64, rtol=0, atol=1e-6)
    assert net.weight.grad.dtype == F
    scale = float(net64.weight.grad.abs().max())
    assert scale > 0
    assert torch.allclose(net.weight.grad.double(), net64.weight.grad, rtol=0,
                          atol=1e-4 * scale)


def test_cloth_rollout_rejects_integers_and_other_devices():
    model = layer()
    n = model.simulator.num_vertices
    with pytest.raises(TypeError, match="density must be a floating-point tensor.*int64"):
        model(density=torch.tensor(1), num_steps=1)
    with pytest.raises(TypeError, match="forces must be a floating-point tensor"):
        model(forces=torch.zeros(n, 3, dtype=torch.int32), num_steps=1)
    with pytest.raises(ValueError, match="x0 must be a CPU tensor, got a tensor on meta"):
        model(x0=torch.zeros(n, 3, dtype=F, device="meta"), num_steps=1)
    with pytest.raises(TypeError, match="v0 must be a torch.Tensor, got list"):
        model(v0=[[0.0, 0.0, 0.0]] * n, num_steps=1)
    assert model(num_steps=1).dtype == D  # no tensor given: float64


def test_cloth_rollout_inside_torch_compile():
    """A compiled float32 model around the layer: one graph break (the rollout runs eagerly,
    so the compiler hands its backend two graphs, neither with a step of the simulator),
    eager's outputs and gradients, and no Cholesky factor left behind."""
    torch.manual_seed(0)
    model = layer()
    mat = model.scene.cloths[0].material
    factors_before = dc.ops.factor_memory()["factors"]  # others' graphs may still hold some

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.mlp = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(),
                                           torch.nn.Linear(8, 1))
            self.cloth = model

        def forward(self, x):
            density = mat.density.float() * torch.exp(0.1 * self.mlp(x)).reshape(())
            return self.cloth(density=density, num_steps=STEPS)[-1, :, 2].mean()

    net = Net()
    x = torch.ones(3)
    graphs = []

    def counting_backend(gm, example_inputs):  # a custom backend: torch.compile's public hook
        graphs.append(gm)
        return gm.forward

    torch.compiler.reset()
    torch.compile(net, backend=counting_backend)(x)
    assert len(graphs) == 2
    assert not [n for g in graphs for n in g.graph.nodes if "diffcloth" in str(n.target)]
    torch.compiler.reset()
    eager = net(x)
    eager.backward()
    grad = net.mlp[0].weight.grad.clone()
    net.zero_grad()
    compiled = torch.compile(net, backend="aot_eager")
    out = compiled(x)
    out.backward()
    assert out.dtype == F and torch.equal(out, eager)
    assert torch.allclose(net.mlp[0].weight.grad, grad, rtol=1e-6, atol=0)
    assert dc.ops.factor_memory()["factors"] == factors_before


def test_projection_layer_in_float32():
    """dc.collision.project on float32 inputs: float32 z and gradients, the float64 solution
    rounded."""
    x = torch.tensor([0.0, 0.0, -0.5], dtype=F, requires_grad=True)
    mass = torch.ones(3, dtype=F)
    G = torch.tensor([[0.0, 0.0, 1.0]], dtype=F)
    h = torch.tensor([0.1], dtype=F, requires_grad=True)  # z_3 >= -0.1
    z = dc.collision.project(x, mass, G, h)
    assert z.dtype == F and torch.equal(z, torch.tensor([0.0, 0.0, -0.1], dtype=F))
    z[2].backward()
    assert x.grad.dtype == h.grad.dtype == F
    assert float(h.grad) == -1.0 and float(x.grad[2]) == 0.0  # the active constraint holds z
    with pytest.raises(TypeError, match="G must be a floating-point tensor"):
        dc.collision.project(x, mass, G.long(), h)
