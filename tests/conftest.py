"""Shared test setup: one thread (the machine has 2 cores and pytest runs beside other work), repo on sys.path."""
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
torch.set_num_threads(1)
