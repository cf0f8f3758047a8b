import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_metashape.meta_dqn.maml import double_dqn_targets
from sb3_metashape.meta_dqn.policies import CnnPolicy, MD3QNPolicy, MlpPolicy, dueling_q
from sb3_metashape.rainbow import MlpPolicy as RainbowMlpPolicy
from sb3_metashape.shaping.prior import Prior

OBS = spaces.Box(-5, 5, (4,), np.float32)
ACT = spaces.Discrete(3)


def make_policy(dueling: bool = True) -> MD3QNPolicy:
    th.manual_seed(0)
    return MlpPolicy(OBS, ACT, lambda _: 1e-3, dueling=dueling)


def test_eq7_max_q_equals_v_exactly():
    policy = make_policy()
    obs = th.randn(64, 4) * 3
    q = policy.q_net(obs)
    value, advantage = policy.q_net.value_and_advantage(obs)
    assert th.equal(q.max(dim=1).values, value)
    # Q = V + A - max A, computed independently
    expected = value[:, None] + advantage - advantage.max(dim=1, keepdim=True).values
    assert th.allclose(q, expected, atol=1e-6)
    # argmax Q = argmax A (data are collected greedily on A in Alg. 2)
    assert th.equal(q.argmax(1), advantage.argmax(1))


def test_dueling_q_uses_max_not_mean():
    value = th.tensor([1.0])
    advantage = th.tensor([[0.0, 2.0, 4.0]])
    assert dueling_q(value, advantage).tolist() == [[-3.0, -1.0, 1.0]]  # mean form would give [-1, 1, 3]


def test_paper_mlp_architecture():
    policy = make_policy()
    linears = [m for m in policy.q_net.trunk if isinstance(m, th.nn.Linear)]
    assert [m.out_features for m in linears] == [32, 32]
    assert policy.q_net.value_head.out_features == 1
    assert policy.q_net.advantage_head.out_features == 3


def test_non_dueling_variant_mddqn():
    policy = make_policy(dueling=False)
    obs = th.randn(16, 4)
    q = policy.q_net(obs)
    value, advantage = policy.q_net.value_and_advantage(obs)
    assert th.equal(value, q.max(dim=1).values)
    assert th.allclose(advantage, q - value[:, None])
    assert not hasattr(policy.q_net, "value_head")


@pytest.mark.parametrize("dueling", [True, False])
def test_prior_modules_compute_the_v_head(dueling):
    policy = make_policy(dueling)
    features_extractor, value_head = policy.q_net.prior_modules()
    prior = Prior(features_extractor, value_head, OBS, gamma=0.99)
    obs = np.random.default_rng(0).normal(size=(10, 4)).astype(np.float32)
    expected = policy.value(th.as_tensor(obs)).detach().numpy()
    np.testing.assert_allclose(prior(obs), expected, rtol=1e-5, atol=1e-6)


def test_cnn_policy_defaults_to_naturecnn_and_no_trunk():
    space = spaces.Box(0, 255, (3, 64, 64), np.uint8)
    policy = CnnPolicy(space, ACT, lambda _: 1e-3)
    assert type(policy.q_net.features_extractor).__name__ == "NatureCNN"
    assert len(policy.q_net.trunk) == 0
    assert policy.q_net(th.zeros(2, 3, 64, 64)).shape == (2, 3)


def test_double_dqn_target_matches_hand_computation():
    online = th.tensor([[1.0, 3.0, 2.0], [5.0, 0.0, 1.0]])
    target = th.tensor([[10.0, 20.0, 30.0], [40.0, 50.0, 60.0]])
    rewards = th.tensor([1.0, 2.0])
    dones = th.tensor([0.0, 1.0])
    discounts = th.tensor([0.9**3, 0.9**2])
    y = double_dqn_targets(online, target, rewards, dones, discounts)
    # row 0: online argmax = action 1 -> target 20; row 1 terminal -> reward only
    assert y.tolist() == pytest.approx([1.0 + 0.729 * 20.0, 2.0])


@pytest.mark.parametrize("policy_class", [MlpPolicy, RainbowMlpPolicy], ids=["md3qn", "rainbow"])
def test_set_training_mode_sets_every_online_module_and_skips_a_mode_already_set(policy_class, monkeypatch):
    """Every module of the online network follows the mode, the target network stays in eval mode, and a call that
    changes nothing does not walk the module tree again."""
    policy = policy_class(OBS, ACT, lambda _: 1e-3)
    for mode in (True, False, True):
        policy.set_training_mode(mode)
        assert policy.training == mode and all(m.training == mode for m in policy.q_net.modules())
        assert not any(m.training for m in policy.q_net_target.modules())
    walks = []
    monkeypatch.setattr(policy.q_net, "set_training_mode", lambda mode: walks.append(mode))
    policy.set_training_mode(True)
    assert walks == []
    policy.set_training_mode(False)
    assert walks == [False]
    policy.q_net.training = True  # the online network's mode changed behind the policy's back: set it again
    policy.training = False
    policy.set_training_mode(False)
    assert walks == [False, False]
