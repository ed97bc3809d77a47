"""Fixtures shared by several test modules (built once per test session)."""

import pytest


@pytest.fixture(scope="session")
def bc_policy(tmp_path_factory):
    """A tiny VLA cloned on press_button, good enough to succeed on some training states and fail on others."""
    from robosteer.vla.bc import train_bc
    from robosteer.vla.config import BCConfig

    out = tmp_path_factory.mktemp("vla") / "bc"
    cfg = BCConfig(tasks="press_button", demos_per_task=16, steps=300, batch=32, lr=3e-3, hidden=32, layers=1,
                   heads=2, keypoints=8, keypoint_weight=20.0, eval_trials=0)
    train_bc(cfg, out, progress=False)
    return out
