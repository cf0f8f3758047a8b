"""Rainbow (C51 + prioritized n-step replay + dueling + noisy nets + double Q-learning) for Stable-Baselines3."""

from sb3_metashape.rainbow.buffers import PrioritizedReplayBuffer
from sb3_metashape.rainbow.policies import CnnPolicy, MlpPolicy, RainbowPolicy
from sb3_metashape.rainbow.rainbow import Rainbow

__all__ = ["Rainbow", "RainbowPolicy", "MlpPolicy", "CnnPolicy", "PrioritizedReplayBuffer"]
