import os

import pytest
import torch

# One torch thread per test worker: on a 2-core box, extra threads next to a busy process slow DQN ~10x.
torch.set_num_threads(int(os.environ.get("SB3_METASHAPE_TORCH_THREADS", "1")))
