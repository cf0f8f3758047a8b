"""PEARL's posterior and MQL's propensity weights against closed forms (issue 18's building blocks)."""

import numpy as np
import pytest
import torch as th

from sb3_metashape.context import (
    ContextEncoder,
    PropensityClassifier,
    effective_sample_size,
    kl_to_standard_normal,
    product_of_gaussians,
)


def test_the_product_of_gaussian_factors_is_the_normalised_product_of_their_densities():
    generator = th.Generator().manual_seed(0)
    means = th.randn(4, 3, generator=generator, dtype=th.float64)
    variances = th.rand(4, 3, generator=generator, dtype=th.float64) + 0.1
    mean, variance = product_of_gaussians(means, variances)
    # closed form, by completing the square in the sum of the factors' log densities, on a grid per latent dim
    grid = th.linspace(-6, 6, 200001, dtype=th.float64)
    for d in range(3):
        log_density = (-(grid[:, None] - means[:, d]).square() / (2 * variances[:, d])).sum(-1)
        density = th.exp(log_density - log_density.max())
        density /= th.trapezoid(density, grid)
        grid_mean = th.trapezoid(grid * density, grid)
        grid_variance = th.trapezoid((grid - grid_mean).square() * density, grid)
        assert mean[d].item() == pytest.approx(grid_mean.item(), abs=1e-6)
        assert variance[d].item() == pytest.approx(grid_variance.item(), rel=1e-5)


def test_one_factor_is_its_own_product_and_the_kl_is_zero_at_the_prior():
    means, variances = th.tensor([[0.3, -1.0]]), th.tensor([[0.5, 2.0]])
    mean, variance = product_of_gaussians(means, variances)
    th.testing.assert_close(mean, means[0])
    th.testing.assert_close(variance, variances[0])
    assert kl_to_standard_normal(th.zeros(2), th.ones(2)).item() == pytest.approx(0.0)
    expected = th.distributions.kl_divergence(th.distributions.Normal(means[0], variances[0].sqrt()),
                                              th.distributions.Normal(0.0, 1.0)).sum()
    assert kl_to_standard_normal(mean, variance).item() == pytest.approx(expected.item(), rel=1e-6)


def test_the_encoder_posterior_narrows_with_more_context():
    th.manual_seed(0)
    encoder = ContextEncoder(transition_dim=5, latent_dim=2)
    context = th.randn(3, 8, 5)  # 3 tasks, 8 transitions each
    mean, variance = encoder(context)
    assert mean.shape == variance.shape == (3, 2)
    _, fewer = encoder(context[:, :4])
    assert (variance < fewer).all()  # every factor adds precision


def test_propensity_weights_match_the_true_density_ratio():
    generator = th.Generator().manual_seed(0)
    train = th.randn(4000, 1, generator=generator, dtype=th.float64)  # meta-training data: N(0, 1)
    new = th.randn(1000, 1, generator=generator, dtype=th.float64) + 1.0  # the new task's: N(1, 1)
    classifier = PropensityClassifier(1).double().fit(train, new)
    x = th.linspace(-1.5, 2.5, 9, dtype=th.float64)[:, None]
    true_ratio = th.exp(x[:, 0] - 0.5)  # N(1, 1) / N(0, 1)
    np.testing.assert_allclose(classifier.density_ratio(x).numpy(), true_ratio.numpy(), rtol=0.1)  # measured: 0.04
    weights = classifier.density_ratio(train)
    assert 0.0 < effective_sample_size(weights).item() < 1.0
    assert effective_sample_size(th.ones(10)).item() == pytest.approx(1.0)
