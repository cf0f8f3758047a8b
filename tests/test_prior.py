"""Prior: evaluation (batches by torch, one observation by numpy for MLPs, preprocessing as SB3), the file format,
atomic saves and every rejected input."""

from __future__ import annotations

import copy
import hashlib
import io
import os
import pickle

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import FlattenExtractor, NatureCNN
from stable_baselines3.common.vec_env import VecTransposeImage
from torch import nn

import sb3_metashape.common.files
import sb3_metashape.shaping.prior
from sb3_metashape.common.extractors import MazeCNN
from sb3_metashape.context.policies import ContextMD3QNetwork
from sb3_metashape.meta_dqn.policies import MD3QNetwork
from sb3_metashape.shaping import architecture
from sb3_metashape.shaping.architecture import describe_network, describe_space, register_prior_module
from sb3_metashape.shaping.potentials import RandomNetworkPotential
from sb3_metashape.shaping.prior import Prior, PriorFileError, check_gamma
from sb3_metashape.version import __version__

BOX = spaces.Box(-2.0, 3.0, (5,), np.float32)
IMAGE = spaces.Box(0, 255, (64, 64, 3), np.uint8)


def mlp_network(space=BOX, net_arch=(64, 64), activation=nn.ReLU, dueling=True, seed=0):
    th.manual_seed(seed)
    extractor = FlattenExtractor(space)
    return MD3QNetwork(space, spaces.Discrete(3), extractor, extractor.features_dim, list(net_arch), activation,
                       dueling=dueling)


def mlp_prior(**kwargs):
    network = mlp_network(**kwargs)
    return Prior(*network.prior_modules(), kwargs.get("space", BOX), 0.95, metadata={"algorithm": "test"}), network


def batch(space, n, seed=0):
    sampler = copy.deepcopy(space)
    sampler.seed(seed)
    return np.stack([sampler.sample() for _ in range(n)])


def write_prior_file(path, payload, version=2):
    """A prior file as docs/prior.md describes the format: header line with the body's sha256, then torch.save."""
    buffer = io.BytesIO()
    th.save(payload, buffer)
    body = buffer.getvalue()
    path.write_bytes(f"sb3_metashape.Prior {version} sha256={hashlib.sha256(body).hexdigest()}\n".encode() + body)


def network_data(module):
    return {"architecture": describe_network(module), "state_dict": module.state_dict()}


def valid_payload(prior):
    """The body of format 2, as docs/prior.md describes it."""
    return {"features_extractor": network_data(prior.features_extractor), "value_head": network_data(prior.value_head),
            "observation_space": describe_space(prior.observation_space), "gamma": prior.gamma,
            "normalize_images": True, "transpose_images": prior.transpose_images, "metadata": "{}"}


def pickled_payload(prior):
    """The body of format 1: the modules and the space pickled."""
    return {"features_extractor": prior.features_extractor, "value_head": prior.value_head,
            "observation_space": prior.observation_space, "gamma": prior.gamma, "normalize_images": True,
            "transpose_images": prior.transpose_images, "metadata": {}}


# --- evaluation --------------------------------------------------------------------------------------------
TOL = dict(rtol=1e-6, atol=1e-6)  # one observation alone and in a batch: float32 rounding (docs/prior.md)


@pytest.mark.parametrize("activation", [nn.ReLU, nn.Tanh])
@pytest.mark.parametrize("dueling", [True, False])
def test_values_are_the_md3qn_value_in_a_batch_and_one_at_a_time(activation, dueling):
    prior, network = mlp_prior(activation=activation, dueling=dueling)
    assert prior._mlp is not None  # MD3QN and MDDQN MLP priors: value() multiplies by numpy
    obs = batch(BOX, 200)
    values = prior(obs)
    assert values.shape == (200,) and values.dtype == np.float64
    with th.no_grad():
        expected = network.value(th.as_tensor(obs)).numpy()
    np.testing.assert_allclose(values, expected, rtol=1e-5, atol=1e-6)
    single = [prior.value(o) for o in obs]
    assert all(type(v) is float for v in single)
    np.testing.assert_allclose(single, values, **TOL)
    assert len(set(single)) > 100


@pytest.mark.parametrize("net_arch, n_inputs", [((7,), 5), ((256, 128), 5), ((32, 32), 1), ((32, 32), 300)])
def test_value_of_one_observation_equals_its_batch_row(net_arch, n_inputs):
    space = spaces.Box(-2.0, 3.0, (n_inputs,), np.float32)
    prior, _ = mlp_prior(space=space, net_arch=net_arch)
    obs = batch(space, 64, seed=1)
    values = prior(obs)
    np.testing.assert_allclose([prior.value(o) for o in obs], values, **TOL)
    for n in (1, 3, 17):
        np.testing.assert_allclose(prior(obs[:n]), values[:n], **TOL)
    np.testing.assert_allclose(prior(obs[1::2]), values[1::2], **TOL)  # strided rows


def maze_cnn_network(seed=0, space=spaces.Box(0, 255, (3, 8, 8), np.uint8)):
    th.manual_seed(seed)
    extractor = MazeCNN(space, features_dim=32, channels=(8, 16))  # 3x3 convolutions with padding 1
    return MD3QNetwork(space, spaces.Discrete(4), extractor, extractor.features_dim, [16])


@pytest.mark.parametrize("kind", ["nature", "maze"])
def test_value_of_one_image_equals_its_batch_row_in_both_layouts(kind):
    if kind == "nature":
        prior, space = RandomNetworkPotential(IMAGE, seed=1, n_actions=4), IMAGE
    else:
        space = spaces.Box(0, 255, (8, 8, 3), np.uint8)
        prior = Prior(*maze_cnn_network().prior_modules(), space, 0.9)
    assert prior._mlp is None  # CNNs: torch
    frames = batch(space, 5, seed=2)
    values = prior(frames)
    for frame, expected in zip(frames, values):
        assert prior.value(frame) == pytest.approx(expected, rel=1e-6, abs=1e-6)
        # channel-first, as SB3 feeds a CnnPolicy
        assert prior.value(frame.transpose(2, 0, 1)) == pytest.approx(expected, rel=1e-6, abs=1e-6)
    assert len(set(values)) == 5  # the values depend on the frames
    with pytest.raises(ValueError, match="do not match the prior's observation space"):
        prior.value(frames[0][:, :, :2])


def test_value_sees_in_place_updates_and_survives_copies():
    prior, _ = mlp_prior()
    obs = batch(BOX, 4)
    before = [prior.value(o) for o in obs]
    with th.no_grad():
        prior.value_head[1].bias += 1.0  # Sequential(trunk, Linear, squeeze): the V layer
    np.testing.assert_allclose([prior.value(o) for o in obs], np.add(before, 1.0), rtol=1e-6)
    for clone in (copy.deepcopy(prior), pickle.loads(pickle.dumps(prior))):
        np.testing.assert_array_equal([clone.value(o) for o in obs], [prior.value(o) for o in obs])
        with th.no_grad():
            clone.value_head[1].bias += 1.0  # the clone's numpy layers are views of the clone's parameters
        np.testing.assert_allclose([clone.value(o) for o in obs], np.add(before, 2.0), rtol=1e-6)
        np.testing.assert_allclose(clone(obs), np.add(before, 2.0), rtol=1e-6)
        np.testing.assert_allclose([prior.value(o) for o in obs], np.add(before, 1.0), rtol=1e-6)


def test_value_remembers_small_observations_until_the_weights_change(monkeypatch):
    """A CNN prior's value() runs the network once per small observation (by shape, dtype and bytes), sees in-place
    updates of the weights, forgets all at MEMO_SIZE, and does not remember observations of more than
    MEMO_MAX_BYTES; copies start with nothing remembered."""
    space = spaces.Box(0, 255, (8, 8, 3), np.uint8)
    prior = Prior(*maze_cnn_network().prior_modules(), space, 0.9)
    calls = []
    prior.value_head.register_forward_hook(lambda module, args, out: calls.append(len(args[0])))
    frames = batch(space, 3, seed=2)
    expected = prior(frames)
    calls.clear()
    for _ in range(3):  # the value remembered is the one computed
        assert [prior.value(frame) for frame in frames] == pytest.approx(expected, rel=1e-6, abs=1e-6)
    assert calls == [1, 1, 1]
    assert copy.deepcopy(prior)._memo == {}  # as pickle: __getstate__ leaves the memo out
    first_layout = prior.value(frames[0])
    assert prior.value(frames[0].transpose(2, 0, 1)) == pytest.approx(first_layout, rel=1e-6)  # channel-first: another key
    assert prior.value(frames[0].astype(np.float32)) == pytest.approx(first_layout, rel=1e-6)  # another dtype
    assert calls == [1, 1, 1, 1, 1]
    with th.no_grad():
        next(prior.value_head[-2].parameters()).add_(1.0)  # in place: the V layer's weights
    updated = prior.value(frames[0])
    assert updated == pytest.approx(prior(frames[:1])[0], rel=1e-6) and abs(updated - first_layout) > 1e-3
    monkeypatch.setattr(sb3_metashape.shaping.prior, "MEMO_SIZE", 2)
    prior._forget_values()
    for frame in frames:  # the third forgets the first two
        prior.value(frame)
    assert len(prior._memo) == 1
    big = RandomNetworkPotential(IMAGE, seed=1, n_actions=4)  # 64x64x3 frames: 12288 bytes, over MEMO_MAX_BYTES
    frame = batch(IMAGE, 1)[0]
    assert frame.nbytes > sb3_metashape.shaping.prior.MEMO_MAX_BYTES
    assert big.value(frame) == big.value(frame) and big._memo == {}


def test_networks_numpy_does_not_take_are_evaluated_by_torch():
    network = mlp_network()
    extractor, head = network.prior_modules()
    head.register_forward_hook(lambda module, args, out: out * 2)  # hooks only run in torch
    prior = Prior(extractor, head, BOX, 0.9)
    obs = batch(BOX, 6)
    with th.no_grad():
        expected = 2 * network.value(th.as_tensor(obs)).numpy()
    np.testing.assert_allclose(prior(obs), expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([prior.value(o) for o in obs], expected, rtol=1e-5, atol=1e-6)
    th.manual_seed(0)
    leaky = Prior(nn.Flatten(), nn.Sequential(nn.Linear(5, 4), nn.LeakyReLU(0.5), nn.Linear(4, 1)), BOX, 0.9)
    with th.no_grad():
        expected = leaky.value_head(th.as_tensor(obs)).numpy()[:, 0]
    np.testing.assert_allclose([leaky.value(o) for o in obs], expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("layout", ["channel-last", "channel-first"])
def test_image_prior_same_values_channel_last_and_first_and_as_sb3_feeds_the_cnn(layout):
    prior = RandomNetworkPotential(IMAGE, seed=0, n_actions=4)
    assert prior.transpose_images and prior.network_observation_space.shape == (3, 64, 64)
    obs = batch(IMAGE, 3)
    channel_first = np.ascontiguousarray(obs.transpose(0, 3, 1, 2))
    values = prior(obs if layout == "channel-last" else channel_first)
    np.testing.assert_allclose(values, prior(obs.transpose(0, 3, 1, 2)), **TOL)  # a non-contiguous view
    # SB3's pipeline with a CnnPolicy: VecTransposeImage, then the network (whose extract_features divides by 255)
    th.manual_seed(0)
    transposed = VecTransposeImage.transpose_space(IMAGE)
    extractor = NatureCNN(transposed)
    network = MD3QNetwork(transposed, spaces.Discrete(4), extractor, extractor.features_dim, [])
    with th.no_grad():
        expected = network.value(th.as_tensor(channel_first)).numpy()
    np.testing.assert_allclose(values, expected, rtol=1e-5, atol=1e-6)
    prior.check_observation_space(IMAGE)
    prior.check_observation_space(transposed)


def test_image_mlp_prior_scales_and_transposes_like_sb3():
    small = spaces.Box(0, 255, (6, 6, 3), np.uint8)
    transposed = VecTransposeImage.transpose_space(small)
    network = mlp_network(space=transposed, net_arch=(16,))
    prior = Prior(*network.prior_modules(), small, 0.9)
    assert prior._mlp is not None and prior.transpose_images
    obs = batch(small, 5)
    channel_first = np.ascontiguousarray(obs.transpose(0, 3, 1, 2))
    with th.no_grad():
        expected = network.value(th.as_tensor(channel_first)).numpy()  # preprocess_obs: /255
    np.testing.assert_allclose(prior(obs), expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(prior(obs), prior(channel_first), **TOL)
    extractor, head = network.prior_modules()
    raw = Prior(extractor, head, small, 0.9, normalize_images=False, transpose_images=True)
    with th.no_grad():
        unscaled = head(extractor(th.as_tensor(channel_first).float())).numpy()
    np.testing.assert_allclose(raw(obs), unscaled, rtol=1e-5, atol=1e-5)
    assert not np.allclose(raw(obs), prior(obs))
    for each, want in ((prior, expected), (raw, unscaled)):
        # one channel-last frame is scaled, and flattened in the network's channel-first order
        np.testing.assert_allclose([each.value(o) for o in obs], want, rtol=1e-5, atol=1e-5)


def test_discrete_prior_one_hot_as_sb3():
    space = spaces.Discrete(7)
    network = mlp_network(space=space, net_arch=(8,))
    prior = Prior(*network.prior_modules(), space, 0.9)
    obs = np.arange(7)
    extractor, head = network.prior_modules()
    with th.no_grad():
        expected = network.value(th.as_tensor(obs)).numpy()  # extract_features one-hot encodes
        one_hot = head(extractor(preprocess_obs(th.as_tensor(obs), space))).numpy()
    np.testing.assert_allclose(prior(obs), expected, rtol=1e-6)
    np.testing.assert_array_equal(expected, one_hot)


@pytest.mark.parametrize("kind", ["mlp", "cnn"])
def test_an_empty_batch_gives_no_values(kind):
    prior = mlp_prior()[0] if kind == "mlp" else RandomNetworkPotential(IMAGE, seed=0)
    space = BOX if kind == "mlp" else IMAGE
    values = prior(np.zeros((0, *space.shape), space.dtype))
    assert values.shape == (0,) and values.dtype == np.float64


def test_networks_with_other_parameter_dtypes_are_rejected():
    double = mlp_network().double()  # torch cannot take the float32 input
    with pytest.raises(ValueError, match="cannot evaluate an observation.*dtype"):
        Prior(*double.prior_modules(), BOX, 0.9)


def test_bad_batches_are_rejected():
    prior, _ = mlp_prior()
    with pytest.raises(ValueError, match=r"expected a batch of shape \(n, 5\)"):
        prior(np.zeros(5, np.float32))
    with pytest.raises(ValueError, match=r"observations of shape \(2, 4\)"):
        prior(np.zeros((2, 4), np.float32))


def test_networks_that_do_not_fit_the_space_are_rejected():
    with pytest.raises(ValueError, match="cannot evaluate an observation"):
        Prior(nn.Flatten(), nn.Linear(4, 1), BOX, 0.9)  # 5 features into a 4-input layer
    with pytest.raises(ValueError, match="one value per observation"):
        Prior(nn.Flatten(), nn.Linear(5, 2), BOX, 0.9)
    with pytest.raises(ValueError, match="Box and Discrete"):
        Prior(nn.Flatten(), nn.Linear(5, 1), spaces.MultiBinary(5), 0.9)
    with pytest.raises(TypeError, match="value_head must be a torch module"):
        Prior(nn.Flatten(), lambda x: x, BOX, 0.9)
    with pytest.raises(ValueError, match="transpose_images=True needs a channel-last image space"):
        Prior(nn.Flatten(), nn.Linear(5, 1), BOX, 0.9, transpose_images=True)


@pytest.mark.parametrize("bad", [0.0, -1.0, 1.5, float("nan"), float("inf"), "x", None])
def test_gamma_outside_unit_interval(bad):
    with pytest.raises(ValueError, match="gamma must"):
        check_gamma(bad)
    with pytest.raises(ValueError, match="gamma must"):
        Prior(nn.Flatten(), nn.Linear(5, 1), BOX, bad)


def test_check_gamma_accepts_the_interval():
    assert check_gamma(1) == 1.0 and check_gamma(1e-9) == 1e-9 and check_gamma(np.float32(0.5)) == 0.5


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_weights_are_rejected(value, tmp_path):
    head = nn.Linear(5, 1)
    with th.no_grad():
        head.weight[0, 2] = value
    with pytest.raises(ValueError, match=r"non-finite \(NaN or inf\) values in value_head.weight"):
        Prior(nn.Flatten(), head, BOX, 0.9)
    prior = Prior(nn.Flatten(), nn.Linear(5, 1), BOX, 0.9)
    with th.no_grad():
        prior.value_head.bias.fill_(value)
    with pytest.raises(ValueError, match="cannot save a prior with non-finite"):
        prior.save(tmp_path / "p.pt")
    assert not (tmp_path / "p.pt").exists()
    write_prior_file(tmp_path / "p.pt", valid_payload(prior))
    with pytest.raises(PriorFileError, match=r"p.pt: non-finite \(NaN or inf\) values in value_head.bias"):
        Prior.load(tmp_path / "p.pt")


def test_observation_space_mismatch_names_the_difference():
    prior, _ = mlp_prior()
    prior.check_observation_space(spaces.Box(-2.0, 3.0, (5,), np.float32))
    cases = {
        "shape": spaces.Box(-2.0, 3.0, (6,), np.float32),
        "dtype": spaces.Box(-2.0, 3.0, (5,), np.float64),
        r"bounds \(low/high\) differ": spaces.Box(-2.0, 4.0, (5,), np.float32),
        "space type Discrete != Box": spaces.Discrete(5),
    }
    for problem, space in cases.items():
        with pytest.raises(ValueError, match=f"observation space does not match the prior's: {problem}"):
            prior.check_observation_space(space)
    image = RandomNetworkPotential(IMAGE, seed=0)
    with pytest.raises(ValueError, match="shape"):
        image.check_observation_space(spaces.Box(0, 255, (64, 64, 4), np.uint8))


# --- files ---------------------------------------------------------------------------------------------------
def test_save_load_round_trip(tmp_path):
    prior, _ = mlp_prior()
    prior.save(tmp_path / "sub" / "prior.pt")
    assert (tmp_path / "sub" / "prior.pt").read_bytes().startswith(b"sb3_metashape.Prior 2 sha256=")
    loaded = Prior.load(tmp_path / "sub" / "prior.pt")
    obs = batch(BOX, 50)
    np.testing.assert_array_equal(loaded(obs), prior(obs))
    assert loaded.gamma == 0.95 and loaded.observation_space == BOX
    assert loaded.metadata == {"algorithm": "test", "package_version": __version__}
    assert (loaded.normalize_images, loaded.transpose_images) == (True, False)
    assert oct(os.stat(tmp_path / "sub" / "prior.pt").st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_image_prior_round_trip(tmp_path):
    prior = RandomNetworkPotential(IMAGE, seed=2, gamma=0.9)
    prior.save(tmp_path / "image.pt")
    loaded = Prior.load(tmp_path / "image.pt")
    obs = batch(IMAGE, 3)
    np.testing.assert_array_equal(loaded(obs), prior(obs))
    assert loaded.transpose_images and loaded.metadata["seed"] == 2 and loaded.gamma == 0.9


def test_save_is_atomic_when_the_write_fails_midway(tmp_path, monkeypatch):
    old, _ = mlp_prior(seed=0)
    new, _ = mlp_prior(seed=1)
    path = tmp_path / "prior.pt"
    old.save(path)
    old_bytes = path.read_bytes()
    real_write = os.write

    def write_half_then_fail(fd, data):
        real_write(fd, bytes(data[: len(data) // 2]))
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sb3_metashape.common.files.os, "write", write_half_then_fail)
    with pytest.raises(OSError, match="No space left"):
        new.save(path)
    monkeypatch.undo()
    assert path.read_bytes() == old_bytes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["prior.pt"]  # no temporary file left
    np.testing.assert_array_equal(Prior.load(path)(batch(BOX, 3)), old(batch(BOX, 3)))


def test_save_is_atomic_when_the_rename_fails(tmp_path, monkeypatch):
    prior, _ = mlp_prior()

    def fail(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(sb3_metashape.common.files.os, "replace", fail)
    with pytest.raises(KeyboardInterrupt):
        prior.save(tmp_path / "prior.pt")
    assert list(tmp_path.iterdir()) == []


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no prior file at .*missing.pt"):
        Prior.load(tmp_path / "missing.pt")
    with pytest.raises(FileNotFoundError):
        Prior.load(tmp_path)  # a folder


def test_files_that_are_not_priors(tmp_path):
    (tmp_path / "text.pt").write_text("not a prior\n")
    (tmp_path / "empty.pt").write_bytes(b"")
    th.save(nn.Linear(5, 1).state_dict(), tmp_path / "state_dict.pt")
    DQN("MlpPolicy", "CartPole-v1", device="cpu").save(tmp_path / "dqn.zip")
    for name in ("text.pt", "empty.pt", "state_dict.pt", "dqn.zip"):
        with pytest.raises(PriorFileError, match="is not an sb3-metashape prior: files written by Prior.save start"):
            Prior.load(tmp_path / name)


def test_truncated_and_corrupt_files(tmp_path):
    prior, _ = mlp_prior()
    prior.save(tmp_path / "good.pt")
    data = (tmp_path / "good.pt").read_bytes()
    header_length = data.index(b"\n") + 1
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    (tmp_path / "header_only.pt").write_bytes(data[:header_length])
    (tmp_path / "cut_header.pt").write_bytes(data[:40])
    corrupt = bytearray(data)
    corrupt[len(data) // 2] ^= 0x01  # one bit in the weights
    (tmp_path / "corrupt.pt").write_bytes(bytes(corrupt))
    for name in ("truncated.pt", "header_only.pt", "corrupt.pt"):
        with pytest.raises(PriorFileError, match="is truncated or corrupt: its content does not match the checksum"):
            Prior.load(tmp_path / name)
    with pytest.raises(PriorFileError, match="malformed or truncated prior header"):
        Prior.load(tmp_path / "cut_header.pt")


def test_unsupported_format_version(tmp_path):
    prior, _ = mlp_prior()
    write_prior_file(tmp_path / "future.pt", valid_payload(prior), version=3)
    with pytest.raises(PriorFileError, match="prior format version 3 is not supported"):
        Prior.load(tmp_path / "future.pt")


def test_invalid_contents(tmp_path):
    prior, _ = mlp_prior()
    good = valid_payload(prior)
    wrong_shape = {**good["value_head"], "state_dict": nn.Sequential(nn.Linear(5, 7), nn.ReLU(), nn.Linear(7, 3),
                                                                      nn.Linear(3, 1)).state_dict()}
    cases = {
        "lacks gamma": {k: v for k, v in good.items() if k != "gamma"},
        r"gamma must lie in \(0, 1\], got 1.5": {**good, "gamma": 1.5},
        "module class 'Bilinear' is not known here": {
            **good, "value_head": {"architecture": {"module": "Bilinear", "arguments": {}}, "state_dict": {}}},
        "the weights of value_head do not fit its architecture": {**good, "value_head": wrong_shape},
        "not a space description": {**good, "observation_space": {"space": "MultiBinary", "n": 5}},
        "cannot evaluate an observation": {**good, "observation_space": describe_space(spaces.Box(0, 1, (7,)))},
        "metadata is a list": {**good, "metadata": '["x"]'},
        "the prior body is a list": [1, 2],
    }
    for i, (problem, payload) in enumerate(cases.items()):
        write_prior_file(tmp_path / f"{i}.pt", payload)
        with pytest.raises(PriorFileError, match=problem):
            Prior.load(tmp_path / f"{i}.pt")


def test_body_that_is_not_a_torch_archive(tmp_path):
    body = b"not a torch archive"  # a valid header and checksum around a body torch cannot read
    (tmp_path / "p.pt").write_bytes(f"sb3_metashape.Prior 2 sha256={hashlib.sha256(body).hexdigest()}\n".encode()
                                    + body)
    with pytest.raises(PriorFileError, match="cannot be read as tensors and plain data"):
        Prior.load(tmp_path / "p.pt")


class _CreatesAFile:
    """Unpickling this runs ``open(path, "w")``: what a crafted prior file would do."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


@pytest.mark.parametrize("version", [1, 2])
def test_a_pickle_payload_is_refused_and_does_not_run(tmp_path, version):
    prior, _ = mlp_prior()
    marker = tmp_path / "payload_ran"
    payload = {**(valid_payload(prior) if version == 2 else pickled_payload(prior)), "gamma": _CreatesAFile(marker)}
    write_prior_file(tmp_path / "crafted.pt", payload, version=version)  # its writer computed the checksum
    assert not marker.exists()
    refusal = "cannot be read as tensors and plain data" if version == 2 else "pickled modules.*allow_pickle=True"
    with pytest.raises(PriorFileError, match=refusal):
        Prior.load(tmp_path / "crafted.pt")
    assert not marker.exists()


def test_format_1_loads_only_when_pickles_are_allowed_and_saves_as_format_2(tmp_path):
    prior, _ = mlp_prior()
    write_prior_file(tmp_path / "old.pt", pickled_payload(prior), version=1)
    with pytest.raises(PriorFileError, match="format version 1 stores the networks as pickled modules"):
        Prior.load(tmp_path / "old.pt")
    old = Prior.load(tmp_path / "old.pt", allow_pickle=True)
    np.testing.assert_array_equal(old(batch(BOX, 20)), prior(batch(BOX, 20)))
    old.save(tmp_path / "new.pt")
    assert (tmp_path / "new.pt").read_bytes().startswith(b"sb3_metashape.Prior 2 ")
    np.testing.assert_array_equal(Prior.load(tmp_path / "new.pt")(batch(BOX, 20)), prior(batch(BOX, 20)))


def _pearl_prior():
    th.manual_seed(4)
    extractor = FlattenExtractor(BOX)
    network = ContextMD3QNetwork(BOX, spaces.Discrete(3), extractor, extractor.features_dim, latent_dim=3,
                                 net_arch=[16])
    features_extractor, value_head = network.prior_modules()
    with th.no_grad():
        value_head[0].context.fill_(0.5)  # the file keeps the buffer's value, not the zeros it is built with
    return Prior(features_extractor, value_head, BOX, 0.9), BOX


def _tanh_mddqn_prior():
    return mlp_prior(activation=nn.Tanh, dueling=False)[0], BOX


def _maze_prior():
    space = spaces.Box(0, 255, (8, 8, 3), np.uint8)
    return Prior(*maze_cnn_network(seed=3).prior_modules(), space, 0.9, normalize_images=False), space


def _discrete_prior():
    return Prior(*mlp_network(space=spaces.Discrete(7), net_arch=(8,)).prior_modules(), spaces.Discrete(7), 0.9), \
        spaces.Discrete(7)


@pytest.mark.parametrize("make", [_pearl_prior, _tanh_mddqn_prior, _maze_prior, _discrete_prior,
                                  lambda: (RandomNetworkPotential(IMAGE, seed=1), IMAGE)],
                         ids=["pearl", "mddqn-tanh", "mazecnn", "discrete", "naturecnn"])
def test_every_network_kind_round_trips_exactly(tmp_path, make):
    prior, space = make()
    prior.save(tmp_path / "p.pt")
    loaded = Prior.load(tmp_path / "p.pt")
    obs = batch(space, 16)
    np.testing.assert_array_equal(loaded(obs), prior(obs))
    assert str(loaded.value_head) == str(prior.value_head)  # the same layers
    assert loaded.observation_space == space and loaded.normalize_images == prior.normalize_images
    assert loaded.transpose_images == prior.transpose_images
    assert type(loaded.features_extractor) is type(prior.features_extractor)


class _ScaledInput(nn.Module):
    """``linear(scale * x)``: a forgotten ``scale`` shows on inputs other than zeros only."""

    def __init__(self, features: int, scale: float = 1.0) -> None:
        super().__init__()
        self.linear = nn.Linear(features, 1)
        self.scale = scale

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.linear(self.scale * x)


def test_a_module_outside_the_registry_is_refused_when_saved(tmp_path, monkeypatch):
    monkeypatch.setattr(architecture, "_REGISTRY", dict(architecture._REGISTRY))
    prior = Prior(nn.Flatten(), nn.Sequential(_ScaledInput(5, scale=3.0)), BOX, 0.9)
    with pytest.raises(ValueError, match=r"value_head.0 is a .*_ScaledInput, which prior files cannot hold.*"
                                         "register_prior_module"):
        prior.save(tmp_path / "p.pt")
    register_prior_module(_ScaledInput, ["features"], lambda m: {"features": m.linear.in_features})  # no scale
    with pytest.raises(ValueError, match="would not give back these networks"):
        prior.save(tmp_path / "p.pt")
    assert not (tmp_path / "p.pt").exists()
    architecture._REGISTRY.pop("_ScaledInput")
    register_prior_module(_ScaledInput, ["features", "scale"],
                          lambda m: {"features": m.linear.in_features, "scale": m.scale})
    prior.save(tmp_path / "p.pt")
    np.testing.assert_array_equal(Prior.load(tmp_path / "p.pt")(batch(BOX, 8)), prior(batch(BOX, 8)))
    with pytest.raises(ValueError, match="registered already"):
        register_prior_module(type("_ScaledInput", (nn.Module,), {}))


def test_a_file_passes_a_module_only_the_arguments_it_was_registered_with(tmp_path):
    prior, _ = mlp_prior()
    payload = valid_payload(prior)
    layer = payload["value_head"]["architecture"]["children"][0]["children"][0]  # the trunk's first Linear
    assert layer["module"] == "Linear"
    layer["arguments"]["device"] = "meta"
    write_prior_file(tmp_path / "p.pt", payload)
    with pytest.raises(PriorFileError, match=r"Linear takes the arguments .* from a prior file, not \['device'\]"):
        Prior.load(tmp_path / "p.pt")


@pytest.mark.parametrize("key, value", [("gamma", "0.9"), ("normalize_images", "no"), ("transpose_images", 0)])
def test_mistyped_fields_are_refused(tmp_path, key, value):
    prior, _ = mlp_prior()
    write_prior_file(tmp_path / "p.pt", {**valid_payload(prior), key: value})
    with pytest.raises(PriorFileError, match=f"{key} is a"):
        Prior.load(tmp_path / "p.pt")


def test_the_dtype_of_a_discrete_space_round_trips(tmp_path):
    space = spaces.Discrete(6, dtype=np.int32)
    prior = Prior(*mlp_network(space=spaces.Discrete(6), net_arch=(4,)).prior_modules(), space, 0.9)
    prior.save(tmp_path / "p.pt")
    loaded = Prior.load(tmp_path / "p.pt")
    assert loaded.observation_space.dtype == np.int32
    loaded.check_observation_space(space)


def test_metadata_that_is_not_json_is_refused_when_saved(tmp_path):
    prior = Prior(nn.Flatten(), nn.Linear(5, 1), BOX, 0.9, metadata={"space": BOX})
    with pytest.raises(ValueError, match="metadata is not JSON data"):
        prior.save(tmp_path / "p.pt")
    assert not (tmp_path / "p.pt").exists()


def test_repr_and_to():
    prior, _ = mlp_prior()
    assert "gamma=0.95" in repr(prior) and "trained_by=test" in repr(prior)
    obs = batch(BOX, 3)
    assert prior.to("cpu") is prior
    np.testing.assert_allclose([prior.value(o) for o in obs], prior(obs), **TOL)
