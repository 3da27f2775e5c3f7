"""Test-wide settings: one torch thread (the machine has 2 cores; small nets run fastest on one)."""

import torch

torch.set_num_threads(1)
