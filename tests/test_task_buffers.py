"""TaskReplayBuffers' vectorised n-step sampling against SB3's NStepReplayBuffer."""

import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.buffers import NStepReplayBuffer

from sb3_metashape.meta_dqn.buffers import TaskReplayBuffers

OBS = spaces.Box(-10, 10, (2,), np.float32)
ACT = spaces.Discrete(3)


def random_stream(n, seed):
    rng = np.random.default_rng(seed)
    for t in range(n):
        done = rng.random() < 0.15
        truncated = done and rng.random() < 0.4
        yield (rng.normal(size=(1, 2)).astype(np.float32), rng.normal(size=(1, 2)).astype(np.float32),
               rng.integers(3, size=(1, 1)), rng.normal(size=1).astype(np.float32), np.array([done]),
               [{"TimeLimit.truncated": truncated}])


@pytest.mark.parametrize("n_transitions", [7, 40, 63])  # not full, full and wrapped
def test_n_step_samples_equal_sb3(n_transitions):
    ours = TaskReplayBuffers(25, OBS, ACT, device="cpu", n_envs=1, n_steps=3, gamma=0.9)
    ours.set_tasks(["task"])
    sb3 = NStepReplayBuffer(25, OBS, ACT, device="cpu", n_envs=1, n_steps=3, gamma=0.9)
    for transition in random_stream(n_transitions, seed=n_transitions):
        ours.add(*transition)
        sb3.add(*transition)
    size = ours.size("task")
    rows = np.arange(size)
    mine = ours._get_samples(np.zeros(size, dtype=np.int64), rows)
    theirs = sb3._get_samples(rows)
    for field in ("observations", "actions", "next_observations", "dones", "rewards", "discounts"):
        np.testing.assert_allclose(getattr(mine, field).numpy().reshape(size, -1),
                                   getattr(theirs, field).numpy().reshape(size, -1), rtol=1e-6, err_msg=field)


def test_tasks_get_their_own_rings_and_the_cut_is_a_time_limit():
    buffers = TaskReplayBuffers(10, OBS, ACT, device="cpu", n_envs=2, n_steps=2, gamma=0.5)
    buffers.set_tasks(["a", "b"])
    obs = np.array([[1.0, 1.0], [2.0, 2.0]], dtype=np.float32)
    for _ in range(3):
        buffers.add(obs, obs + 10, np.zeros((2, 1)), np.array([1.0, 2.0]), np.array([False, False]), [{}, {}])
    buffers.end_collection()
    assert buffers.size("a") == buffers.size("b") == 3
    assert buffers.timeouts[buffers.slots["a"], 2] and buffers.dones[buffers.slots["a"], 2]
    buffers.set_tasks(["c", "a"])  # new slot for c; a continues its ring
    buffers.add(obs, obs + 10, np.zeros((2, 1)), np.array([3.0, 4.0]), np.array([False, False]), [{}, {}])
    assert buffers.size("a") == 4 and buffers.size("c") == 1 and len(buffers.slots) == 3
    sample = buffers._get_samples(np.array([buffers.slots["a"]] * 2), np.array([1, 2]))
    # row 1: 1 + 0.5 * 1 (two steps, bootstraps); row 2 ends at the cut: reward 1, one step, not terminal
    assert sample.rewards.flatten().tolist() == [1.5, 1.0]
    assert sample.discounts.flatten().tolist() == [0.25, 0.5]
    assert sample.dones.flatten().tolist() == [0.0, 0.0]
    batch = buffers.sample(["a", "b", "a"], 4)
    assert batch.observations.shape == (12, 2)
    assert (batch.observations[4:8] == 2.0).all()  # b only ever saw env 1
    assert set(batch.observations[:4, 0].tolist()) <= {1.0, 2.0}  # a: env 0, then env 1


@pytest.mark.parametrize("n_tasks", [None, 5])
def test_slots_grow_or_are_allocated_once_keeping_the_data(n_tasks):
    buffers = TaskReplayBuffers(4, OBS, ACT, device="cpu", n_envs=2, n_tasks=n_tasks)
    assert len(buffers.pos) == (2 if n_tasks is None else 5)
    for round_ in range(3):  # tasks t0..t5: six slots, more than allocated either way
        buffers.set_tasks([f"t{2 * round_}", f"t{2 * round_ + 1}"])
        obs = np.array([[2.0 * round_, 0.0], [2.0 * round_ + 1, 0.0]], dtype=np.float32)
        buffers.add(obs, obs, np.zeros((2, 1)), np.zeros(2), np.array([False, False]), [{}, {}])
    assert len(buffers.slots) == 6 and len(buffers.pos) >= 6
    for i in range(6):
        assert buffers.size(f"t{i}") == 1
        assert buffers.observations[buffers.slots[f"t{i}"], 0, 0] == i


def test_meta_training_allocates_a_slot_per_task_of_the_split():
    from sb3_metashape import MetaDQN, NaiveAveragingDQN
    from sb3_metashape.tasks import CartPoles

    train, _ = CartPoles().split(12, 1, seed=0)
    assert len(MetaDQN("MlpPolicy", train, meta_batch_size=3).replay_buffer.pos) == 12
    assert len(NaiveAveragingDQN("MlpPolicy", train, meta_batch_size=3).replay_buffer.pos) == 3


def test_pickling_keeps_the_used_slots_only_and_restores_the_capacity():
    import pickle

    images = spaces.Box(0, 255, (16, 16, 3), np.uint8)
    sizes = {}
    for n_tasks in (None, 40):
        buffers = TaskReplayBuffers(100, images, ACT, device="cpu", n_envs=2, n_tasks=n_tasks)
        buffers.set_tasks(["a", "b"])
        frame = np.full((2, 16, 16, 3), 7, np.uint8)
        for _ in range(3):
            buffers.add(frame, frame, np.zeros((2, 1)), np.ones(2), np.array([False, False]), [{}, {}])
        data = pickle.dumps(buffers)
        sizes[n_tasks] = len(data)
        restored = pickle.loads(data)
        assert len(restored.pos) == len(buffers.pos) and restored.slots == buffers.slots
        for name in ("observations", "rewards", "pos", "full", "dones"):
            np.testing.assert_array_equal(getattr(restored, name), getattr(buffers, name))
        restored.set_tasks(["c", "d"])  # new slots after the restore still work
        restored.add(frame, frame, np.zeros((2, 1)), np.ones(2), np.array([False, False]), [{}, {}])
        assert restored.size("c") == 1 and restored.size("a") == 3
    assert sizes[40] < 1.1 * sizes[None]  # the 38 unused slots are not written
