"""What the package's value-based policies share beyond SB3's ``BasePolicy``."""

from __future__ import annotations

from torch import nn

__all__ = ["OnlineNetworkTrainingMode"]


class OnlineNetworkTrainingMode:
    """A mixin for an SB3 policy with an online network ``q_net`` and a target network that stays in eval mode, as
    SB3's ``DQNPolicy``: :meth:`set_training_mode` sets the online network's mode, and skips the call when the policy
    and ``q_net`` are in that mode already. SB3 calls it before every action and every gradient step, and walking the
    module tree costs more than a forward pass of a small network."""

    q_net: nn.Module
    training: bool

    def set_training_mode(self, mode: bool) -> None:
        """Put the online network in training or evaluation mode (the target network stays in evaluation mode).

        :param mode: if true, set to training mode, else set to evaluation mode
        """
        if self.training != mode or self.q_net.training != mode:
            self.q_net.set_training_mode(mode)  # type: ignore[operator]
            self.training = mode
