"""The meta-gradient of eq. 8/9 against independent computations."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import FlattenExtractor, NatureCNN

from sb3_metashape.common.extractors import MazeCNN
from sb3_metashape.meta_dqn.maml import TDBatch, inner_step, meta_loss_loop, meta_loss_vmap, stack_batches, td_loss
from sb3_metashape.meta_dqn.policies import MD3QNetwork

ALPHA = 0.3


class DuelingMLP(th.nn.Module):
    """A float64-capable dueling net (SB3's preprocessing casts observations to float32)."""

    def __init__(self, obs_dim, n_actions, hidden):
        super().__init__()
        self.trunk = th.nn.Sequential(th.nn.Linear(obs_dim, hidden), th.nn.Tanh())
        self.value = th.nn.Linear(hidden, 1)
        self.advantage = th.nn.Linear(hidden, n_actions)

    def forward(self, obs):
        latent = self.trunk(obs)
        advantage = self.advantage(latent)
        return self.value(latent) + advantage - advantage.max(dim=-1, keepdim=True).values


def tiny_net(obs_dim=2, n_actions=2, hidden=(3,), dtype=th.float64, seed=0):
    """The package's MD3QN network in float32; an equivalent plain module in float64."""
    th.manual_seed(seed)
    if dtype == th.float64:
        return DuelingMLP(obs_dim, n_actions, hidden[0]).to(dtype)
    space = spaces.Box(-1, 1, (obs_dim,), np.float32)
    return MD3QNetwork(space, spaces.Discrete(n_actions), FlattenExtractor(space), obs_dim, list(hidden))


def batches(k, b, obs_dim=2, n_actions=2, dtype=th.float64, seed=1):
    g = th.Generator().manual_seed(seed)
    return [TDBatch(th.randn(b, obs_dim, generator=g, dtype=dtype), th.randint(0, n_actions, (b,), generator=g),
                    th.randn(b, generator=g, dtype=dtype)) for _ in range(k)]


def meta_gradient(fn, net, inner, outer, first_order=False):
    params = dict(net.named_parameters())
    loss, _ = fn(net, params, inner, outer, ALPHA, first_order)
    return loss, th.autograd.grad(loss, list(params.values()))


@pytest.mark.parametrize("dtype,tol", [(th.float32, 1e-6), (th.float64, 1e-14)])
@pytest.mark.parametrize("first_order", [False, True])
def test_vmap_and_loop_give_the_same_meta_gradient(dtype, tol, first_order):
    net = tiny_net(obs_dim=4, hidden=(32, 32) if dtype == th.float32 else (32,), dtype=dtype)
    inner, outer = batches(10, 32, obs_dim=4, dtype=dtype, seed=1), batches(10, 32, obs_dim=4, dtype=dtype, seed=2)
    loss_loop, g_loop = meta_gradient(meta_loss_loop, net, inner, outer, first_order)
    loss_vmap, g_vmap = meta_gradient(meta_loss_vmap, net, stack_batches(inner), stack_batches(outer), first_order)
    assert abs(loss_loop.item() - loss_vmap.item()) < tol * 10
    for a, b in zip(g_loop, g_vmap):
        assert th.allclose(a, b, atol=tol, rtol=0)


@pytest.mark.parametrize("form", ["loop", "vmap"])
def test_meta_gradient_matches_finite_differences(form):
    """Second-order MAML gradient == central differences of the whole meta-objective (inner step included)."""
    net = tiny_net()
    inner, outer = batches(3, 5, seed=3), batches(3, 5, seed=4)
    if form == "vmap":
        _, grads = meta_gradient(meta_loss_vmap, net, stack_batches(inner), stack_batches(outer))
    else:
        _, grads = meta_gradient(meta_loss_loop, net, inner, outer)
    analytic = th.cat([g.flatten() for g in grads])

    flat = th.cat([p.detach().flatten() for p in net.parameters()])
    names_shapes = [(n, p.shape) for n, p in net.named_parameters()]

    def objective(vector):
        params, offset = {}, 0
        for name, shape in names_shapes:
            size = int(np.prod(shape))
            params[name] = vector[offset:offset + size].view(shape).clone().requires_grad_(True)
            offset += size
        return meta_loss_loop(net, params, inner, outer, ALPHA)[0].item()

    eps = 1e-6
    numeric = th.zeros_like(flat)
    for i in range(len(flat)):
        step = th.zeros_like(flat)
        step[i] = eps
        numeric[i] = (objective(flat + step) - objective(flat - step)) / (2 * eps)
    assert th.allclose(analytic, numeric, atol=1e-7, rtol=1e-6), (analytic - numeric).abs().max()


def test_first_order_differs_from_second_order():
    net = tiny_net(hidden=(8,))
    inner, outer = batches(4, 16, seed=5), batches(4, 16, seed=6)
    _, second = meta_gradient(meta_loss_loop, net, inner, outer, first_order=False)
    _, first = meta_gradient(meta_loss_loop, net, inner, outer, first_order=True)
    difference = max((a - b).abs().max().item() for a, b in zip(first, second))
    assert difference > 1e-6


def test_first_order_is_the_gradient_at_phi():
    """FOMAML: grad_theta L(phi(theta)) with the inner gradient treated as constant == grad_phi L(phi)."""
    net = tiny_net(hidden=(8,))
    (inner,), (outer,) = batches(1, 16, seed=7), batches(1, 16, seed=8)
    _, first = meta_gradient(meta_loss_loop, net, [inner], [outer], first_order=True)
    params = dict(net.named_parameters())
    phi, _ = inner_step(net, params, inner, ALPHA, first_order=True)
    phi = {k: v.detach().requires_grad_(True) for k, v in phi.items()}
    from torch.func import functional_call

    loss = td_loss(functional_call(net, phi, (outer.observations,)), outer.actions, outer.targets)
    at_phi = th.autograd.grad(loss, list(phi.values()))
    for a, b in zip(first, at_phi):
        assert th.allclose(a, b, atol=1e-12)


def test_inner_step_is_one_sgd_step_on_the_td_loss():
    net = tiny_net()
    (batch,) = batches(1, 8, seed=9)
    params = dict(net.named_parameters())
    phi, loss = inner_step(net, params, batch, ALPHA)
    # independent: an SGD optimizer step on a copy
    import copy

    clone = copy.deepcopy(net)
    optimizer = th.optim.SGD(clone.parameters(), lr=ALPHA)
    td_loss(clone(batch.observations), batch.actions, batch.targets).backward()
    optimizer.step()
    for (name, value), expected in zip(phi.items(), clone.parameters()):
        assert th.allclose(value, expected, atol=1e-14), name
    chosen = net(batch.observations).gather(1, batch.actions[:, None]).squeeze(1)
    assert loss.item() == pytest.approx(((batch.targets - chosen) ** 2).mean().item())


# --- the package's networks: MLPs and CNNs ------------------------------------------------------------------
def md3q_net(kind, seed=0):
    """Float32 MD3QN networks (dueling MLP, plain-head MLP, MazeCNN, NatureCNN)."""
    th.manual_seed(seed)
    if kind in ("mlp", "mddqn"):
        space = spaces.Box(-1, 1, (4,), np.float32)
        return MD3QNetwork(space, spaces.Discrete(3), FlattenExtractor(space), 4, [32, 32], dueling=kind == "mlp")
    shape = (3, 8, 8) if kind == "maze" else (3, 36, 36)
    space = spaces.Box(0, 255, shape, np.uint8)
    extractor = MazeCNN(space, features_dim=16, channels=(4, 4)) if kind == "maze" else NatureCNN(space, 32)
    return MD3QNetwork(space, spaces.Discrete(3), extractor, extractor.features_dim, [8])


def image_batches(k, b, shape, n_actions=3, seed=1):
    g = th.Generator().manual_seed(seed)
    return [TDBatch(th.randint(0, 256, (b, *shape), generator=g, dtype=th.uint8),
                    th.randint(0, n_actions, (b,), generator=g), th.randn(b, generator=g)) for _ in range(k)]


@pytest.mark.parametrize("kind", ["mlp", "mddqn", "maze", "nature"])
@pytest.mark.parametrize("first_order,huber", [(False, False), (True, False), (False, True)])
def test_vmap_gives_the_loop_meta_gradient_on_md3qn(kind, first_order, huber):
    net = md3q_net(kind)
    if kind in ("mlp", "mddqn"):
        inner = batches(5, 16, obs_dim=4, n_actions=3, dtype=th.float32, seed=1)
        outer = batches(5, 16, obs_dim=4, n_actions=3, dtype=th.float32, seed=2)
    else:
        shape = net.observation_space.shape
        inner, outer = image_batches(3, 6, shape, seed=1), image_batches(3, 6, shape, seed=2)
    params = dict(net.named_parameters())
    loop, loop_inner = meta_loss_loop(net, params, inner, outer, ALPHA, first_order, huber)
    fast, fast_inner = meta_loss_vmap(net, params, stack_batches(inner), stack_batches(outer), ALPHA, first_order,
                                      huber)
    assert fast.item() == pytest.approx(loop.item(), rel=1e-5)
    assert fast_inner.item() == pytest.approx(loop_inner.item(), rel=1e-5)
    for (name, _), a, b in zip(params.items(), th.autograd.grad(loop, list(params.values())),
                               th.autograd.grad(fast, list(params.values()))):
        assert th.allclose(a, b, atol=1e-5, rtol=1e-4), (name, (a - b).abs().max())


class TinyCNN(th.nn.Module):
    """A float64 MazeCNN with a linear Q head (MD3QNetwork's preprocessing would cast to float32)."""

    def __init__(self, n_actions=3):
        super().__init__()
        space = spaces.Box(0, 1, (2, 4, 4), np.float32)
        self.features = MazeCNN(space, features_dim=5, channels=(3, 3), normalized_image=True)
        self.head = th.nn.Linear(5, n_actions)

    def forward(self, obs):
        return self.head(self.features(obs))


@pytest.mark.parametrize("first_order", [False, True])
def test_cnn_meta_gradient_matches_finite_differences(first_order):
    """Float64 tiny MazeCNN: the vmap meta-gradient == the loop's == central differences of the meta-objective
    along random directions (second order; first order drops the inner step's dependence on theta, so there it
    must differ from the differences)."""
    th.manual_seed(0)
    net = TinyCNN().double()
    g = th.Generator().manual_seed(1)
    inner, outer = ([TDBatch(th.rand(6, 2, 4, 4, generator=g, dtype=th.float64), th.randint(0, 3, (6,), generator=g),
                             th.randn(6, generator=g, dtype=th.float64)) for _ in range(2)] for _ in range(2))
    theta = {name: p.detach().clone().requires_grad_(True) for name, p in net.named_parameters()}
    _, vmap_grads = meta_gradient(meta_loss_vmap, net, stack_batches(inner), stack_batches(outer), first_order)
    _, loop_grads = meta_gradient(meta_loss_loop, net, inner, outer, first_order)
    for a, b in zip(vmap_grads, loop_grads):
        assert th.allclose(a, b, atol=1e-12, rtol=1e-10)

    def objective(step, direction):
        moved = {name: (p + step * direction[name]).detach().requires_grad_(True) for name, p in theta.items()}
        return meta_loss_loop(net, moved, inner, outer, ALPHA)[0].item()

    for _ in range(2):
        direction = {name: th.randn(p.shape, generator=g, dtype=th.float64) for name, p in theta.items()}
        along = sum((grad * direction[name]).sum() for grad, name in zip(vmap_grads, theta)).item()
        eps = 1e-6
        numeric = (objective(eps, direction) - objective(-eps, direction)) / (2 * eps)
        if first_order:
            assert along != pytest.approx(numeric, rel=1e-4)
        else:
            assert along == pytest.approx(numeric, rel=1e-6)
