"""Shared test fixtures."""

import pytest
import torch

SYSTEM_NAMES = ["pendulum", "pendubot", "cartpole", "quadrotor2d"]


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    yield


def devices():
    """CPU always; CUDA when present (the code is device-agnostic)."""
    out = ["cpu"]
    if torch.cuda.is_available():
        out.append("cuda")
    return out
