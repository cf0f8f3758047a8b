"""The meta-gradient of eq. 8/9 against independent computations."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import FlattenExtractor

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


def test_meta_gradient_matches_finite_differences():
    """Second-order MAML gradient == central differences of the whole meta-objective (inner step included)."""
    net = tiny_net()
    inner, outer = batches(3, 5, seed=3), batches(3, 5, seed=4)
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


# --- the task-batched form (batched matmuls, grouped convolutions) ------------------------------------------
def md3q_net(kind, seed=0):
    """Float32 MD3QN networks of each kind the task-batched form covers, with their observations' shape."""
    from stable_baselines3.common.torch_layers import NatureCNN

    from sb3_metashape.common.extractors import MazeCNN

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
def test_batched_gives_the_loop_meta_gradient(kind, first_order, huber):
    from sb3_metashape.meta_dqn.maml import meta_loss_batched

    net = md3q_net(kind)
    shape = net.observation_space.shape
    if kind in ("mlp", "mddqn"):
        inner, outer = batches(5, 16, obs_dim=4, n_actions=3, dtype=th.float32, seed=1), \
            batches(5, 16, obs_dim=4, n_actions=3, dtype=th.float32, seed=2)
    else:
        inner, outer = image_batches(3, 6, shape, seed=1), image_batches(3, 6, shape, seed=2)
    params = dict(net.named_parameters())
    loop, _ = meta_loss_loop(net, params, inner, outer, ALPHA, first_order, huber)
    batched, _ = meta_loss_batched(net, params, stack_batches(inner), stack_batches(outer), ALPHA, first_order, huber)
    assert batched.item() == pytest.approx(loop.item(), rel=1e-5)
    for (name, _), a, b in zip(params.items(), th.autograd.grad(loop, list(params.values())),
                               th.autograd.grad(batched, list(params.values()))):
        assert th.allclose(a, b, atol=1e-5, rtol=1e-4), (name, (a - b).abs().max())


def test_batched_cnn_meta_gradient_matches_finite_differences():
    """Float64, a tiny MazeCNN with a linear read-out: the task-batched second-order MAML gradient (grouped
    convolutions, batched matmuls) == the per-task loop == central differences, along a random direction."""
    from torch.func import functional_call

    from sb3_metashape.common.extractors import MazeCNN
    from sb3_metashape.meta_dqn.task_batched import task_batched_forward

    th.manual_seed(0)
    net = MazeCNN(spaces.Box(0, 255, (2, 4, 4), np.uint8), features_dim=5, channels=(3, 3)).double()
    k, b = 2, 6
    g = th.Generator().manual_seed(1)
    x_in, x_out = th.randn(2, k, b, 2, 4, 4, generator=g, dtype=th.float64)
    y_in, y_out = th.randn(2, k, b, generator=g, dtype=th.float64)
    readout = th.randn(5, generator=g, dtype=th.float64)

    def loop(params):
        total = 0.0
        for i in range(k):
            inner = ((functional_call(net, params, (x_in[i],)) @ readout - y_in[i]) ** 2).mean()
            grads = th.autograd.grad(inner, list(params.values()), create_graph=True)
            phi = {name: p - ALPHA * grad for (name, p), grad in zip(params.items(), grads)}
            total = total + ((functional_call(net, phi, (x_out[i],)) @ readout - y_out[i]) ** 2).mean()
        return total / k

    def batched(params):
        theta = {name: p.expand(k, *p.shape) for name, p in params.items()}
        inner = ((task_batched_forward(net, theta, "", x_in) @ readout - y_in) ** 2).mean(-1)
        grads = th.autograd.grad(inner.sum(), list(theta.values()), create_graph=True)
        phi = {name: p - ALPHA * grad for (name, p), grad in zip(theta.items(), grads)}
        return ((task_batched_forward(net, phi, "", x_out) @ readout - y_out) ** 2).mean(-1).mean()

    theta = {name: p.detach().clone().requires_grad_(True) for name, p in net.named_parameters()}
    direction = {name: th.randn(p.shape, generator=g, dtype=th.float64) for name, p in theta.items()}

    def along(fn):
        grads = th.autograd.grad(fn(theta), list(theta.values()))
        return sum((grad * direction[name]).sum() for grad, name in zip(grads, theta)).item()

    def moved(step):
        return {name: (p + step * direction[name]).detach().requires_grad_(True) for name, p in theta.items()}

    eps = 1e-6
    numeric = (loop(moved(eps)).item() - loop(moved(-eps)).item()) / (2 * eps)
    assert along(batched) == pytest.approx(along(loop), rel=1e-12)
    assert along(batched) == pytest.approx(numeric, rel=1e-6)


def test_task_batching_coverage():
    from sb3_metashape.meta_dqn.task_batched import supports_task_batching, task_batched_forward

    for kind in ("mlp", "mddqn", "maze", "nature"):
        assert supports_task_batching(md3q_net(kind))
    assert not supports_task_batching(th.nn.Sequential(th.nn.Linear(2, 2), th.nn.LayerNorm(2)))
    assert not supports_task_batching(th.nn.Conv2d(1, 1, 3, padding="same"))
    with pytest.raises(TypeError, match="LayerNorm is not covered"):
        task_batched_forward(th.nn.LayerNorm(2), {}, "", th.zeros(1, 1, 2))


# --- the closed-form meta-gradient of ReLU MLPs -------------------------------------------------------------
@pytest.mark.parametrize("dueling,net_arch", [(True, [32, 32]), (False, [32, 32]), (True, [])])
@pytest.mark.parametrize("first_order,huber", [(False, False), (True, False), (False, True), (True, True)])
def test_analytic_gives_the_loop_meta_gradient(dueling, net_arch, first_order, huber):
    from sb3_metashape.meta_dqn.analytic_maml import meta_loss_analytic

    th.manual_seed(0)
    space = spaces.Box(-1, 1, (4,), np.float32)
    net = MD3QNetwork(space, spaces.Discrete(3), FlattenExtractor(space), 4, net_arch, dueling=dueling)
    inner = batches(5, 16, obs_dim=4, n_actions=3, dtype=th.float32, seed=1)
    outer = batches(5, 16, obs_dim=4, n_actions=3, dtype=th.float32, seed=2)
    params = dict(net.named_parameters())
    loop, loop_inner = meta_loss_loop(net, params, inner, outer, ALPHA, first_order, huber)
    analytic, analytic_inner = meta_loss_analytic(net, params, stack_batches(inner), stack_batches(outer), ALPHA,
                                                  first_order, huber)
    assert analytic.item() == pytest.approx(loop.item(), rel=1e-6)
    assert analytic_inner.item() == pytest.approx(loop_inner.item(), rel=1e-6)
    for (name, _), a, b in zip(params.items(), th.autograd.grad(loop, list(params.values())),
                               th.autograd.grad(analytic, list(params.values()))):
        assert th.allclose(a, b, atol=1e-6, rtol=1e-5), (name, (a - b).abs().max())


@pytest.mark.parametrize("dueling,net_arch", [(True, [32, 32]), (False, [32, 32]), (True, [])])
@pytest.mark.parametrize("huber", [False, True])
def test_analytic_td_gradient_is_autograds(dueling, net_arch, huber):
    """Naive averaging's update by the closed form: the TD loss and gradient of autograd on the same 64 rows."""
    from sb3_metashape.meta_dqn.analytic_maml import analytic_td_gradient

    th.manual_seed(0)
    space = spaces.Box(-1, 1, (4,), np.float32)
    net = MD3QNetwork(space, spaces.Discrete(3), FlattenExtractor(space), 4, net_arch, dueling=dueling)
    batch = stack_batches(batches(1, 64, obs_dim=4, n_actions=3, dtype=th.float32, seed=3))
    params = dict(net.named_parameters())
    expected = td_loss(net(batch.observations[0]), batch.actions[0], batch.targets[0], huber)
    loss, grads = analytic_td_gradient(net, params, batch, huber)
    assert loss == pytest.approx(expected.item(), rel=1e-6)
    assert sorted(grads) == sorted(params)
    with pytest.raises(ValueError, match="leading dimension of 1"):
        analytic_td_gradient(net, params, stack_batches(batches(2, 8, obs_dim=4, n_actions=3, dtype=th.float32)))
    for (name, parameter), reference in zip(params.items(), th.autograd.grad(expected, list(params.values()))):
        assert grads[name].shape == parameter.shape and grads[name].dtype == parameter.dtype
        assert th.allclose(grads[name], reference, atol=1e-6, rtol=1e-5), (name, (grads[name] - reference).abs().max())


def test_analytic_coverage():
    from sb3_metashape.meta_dqn.analytic_maml import meta_loss_analytic, supports_analytic_meta_gradient

    assert supports_analytic_meta_gradient(md3q_net("mlp")) and supports_analytic_meta_gradient(md3q_net("mddqn"))
    assert not supports_analytic_meta_gradient(md3q_net("maze"))
    space = spaces.Box(-1, 1, (4,), np.float32)
    tanh = MD3QNetwork(space, spaces.Discrete(3), FlattenExtractor(space), 4, [8], activation_fn=th.nn.Tanh)
    assert not supports_analytic_meta_gradient(tanh)
    net = md3q_net("mlp")
    params = dict(list(net.named_parameters())[:-1])
    inner = stack_batches(batches(2, 4, obs_dim=4, n_actions=3, dtype=th.float32))
    with pytest.raises(ValueError, match="every parameter"):
        meta_loss_analytic(net, params, inner, inner, ALPHA)
