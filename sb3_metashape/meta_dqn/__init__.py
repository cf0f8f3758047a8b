"""Meta-training over a task distribution: ``MetaDQN`` (Algorithm 1), the NAIVE AVERAGING baseline, and what they
share (MD3QN policies, the MAML functions of eq. 8/9, per-task replay buffers)."""

from sb3_metashape.meta_dqn.meta_dqn import MetaDQN
from sb3_metashape.meta_dqn.multitask_dqn import CheckpointError, MultiTaskDQN
from sb3_metashape.meta_dqn.naive_averaging import NaiveAveragingDQN
from sb3_metashape.meta_dqn.policies import CnnPolicy, MD3QNPolicy, MlpPolicy

__all__ = ["CheckpointError", "CnnPolicy", "MD3QNPolicy", "MetaDQN", "MlpPolicy", "MultiTaskDQN", "NaiveAveragingDQN"]
