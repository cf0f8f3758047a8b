"""MQL's parts (Fakoor et al. 2020): the recurrent context of a task's recent history, and the propensity scores (a
logistic classifier between the meta-training data and the new task's, whose odds estimate the density ratio that
reweights meta-training data at meta-test)."""

from __future__ import annotations

import torch as th
from torch import nn

__all__ = ["HistoryEncoder", "PropensityClassifier", "effective_sample_size"]


class HistoryEncoder(nn.Module):
    """MQL's context: a GRU over a task's recent transitions, oldest first; its last hidden state, mapped linearly,
    is the task variable ``z``.

    :param transition_dim: numbers per transition row
    :param latent_dim: size of ``z``
    :param hidden_size: GRU units
    """

    def __init__(self, transition_dim: int, latent_dim: int, hidden_size: int = 64) -> None:
        super().__init__()
        self.gru = nn.GRU(transition_dim, hidden_size, batch_first=True)
        self.readout = nn.Linear(hidden_size, latent_dim)

    def forward(self, history: th.Tensor) -> th.Tensor:
        """``z`` of each history: ``(n_tasks, length, transition_dim) -> (n_tasks, latent_dim)``."""
        _, last = self.gru(history)
        return self.readout(last[-1])


class PropensityClassifier(nn.Module):
    """Logistic regression ``P(new task | x) = sigmoid(w . x + b)``, fitted by L-BFGS on the log loss with a small
    L2 penalty, as MQL fits its classifier on context features.

    Its odds, corrected by the two data sets' sizes, estimate the density ratio ``p_new(x) / p_train(x)``
    (:meth:`density_ratio`): the weight of a meta-training sample at meta-test.

    :param n_features: size of ``x``
    :param l2: L2 penalty on ``w``
    """

    def __init__(self, n_features: int, l2: float = 1e-3) -> None:
        super().__init__()
        self.linear = nn.Linear(n_features, 1)
        self.l2 = l2
        self.log_size_ratio = 0.0  # log(n_train / n_new), set by fit

    def forward(self, x: th.Tensor) -> th.Tensor:
        """The logit of ``P(new task | x)``."""
        return self.linear(x).squeeze(-1)

    def fit(self, train: th.Tensor, new: th.Tensor, max_iter: int = 200) -> PropensityClassifier:
        """Fit on meta-training samples ``train`` (label 0) and new-task samples ``new`` (label 1)."""
        x = th.cat([train, new])
        labels = th.cat([th.zeros(len(train)), th.ones(len(new))]).to(x.dtype)
        optimizer = th.optim.LBFGS(self.parameters(), max_iter=max_iter, line_search_fn="strong_wolfe")

        def closure() -> th.Tensor:
            optimizer.zero_grad()
            loss = nn.functional.binary_cross_entropy_with_logits(self(x), labels)
            loss = loss + self.l2 * self.linear.weight.square().sum()
            loss.backward()
            return loss

        optimizer.step(closure)
        self.log_size_ratio = float(th.log(th.tensor(len(train) / len(new))))
        return self

    def density_ratio(self, x: th.Tensor) -> th.Tensor:
        """``p_new(x) / p_train(x) = odds(x) * n_train / n_new``."""
        with th.no_grad():
            return th.exp(self(x) + self.log_size_ratio)


def effective_sample_size(weights: th.Tensor) -> th.Tensor:
    """The normalised effective sample size ``(sum w)^2 / (n sum w^2)`` in (0, 1] of importance weights (MQL sets its
    proximal term's coefficient from it)."""
    return weights.sum().square() / (len(weights) * weights.square().sum())
