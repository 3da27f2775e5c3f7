"""Test-wide settings: one torch thread per process.

Small nets run fastest on one, and the README runs the tests in 2 pytest-xdist processes on a 2-core
machine: two threads each would oversubscribe the cores.
"""

import torch

torch.set_num_threads(1)
