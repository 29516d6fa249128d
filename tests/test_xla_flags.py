import os

import jax.numpy as jnp

from diffproj import _xla


def test_flags_were_applied_at_import_and_are_not_reapplied_later(monkeypatch):
    jnp.zeros(1).block_until_ready()  # the backend is running now
    assert all(f.split("=")[0] in os.environ.get("XLA_FLAGS", "") for f in _xla.CPU_FLAGS)
    monkeypatch.setenv("XLA_FLAGS", "")
    assert _xla.apply_cpu_flags() is False  # too late: XLA has read its flags
    assert os.environ["XLA_FLAGS"] == ""


def test_opt_out(monkeypatch):
    monkeypatch.setenv("DIFFPROJ_KEEP_XLA_FLAGS", "1")
    monkeypatch.setenv("XLA_FLAGS", "--something")
    assert _xla.apply_cpu_flags() is False
    assert os.environ["XLA_FLAGS"] == "--something"
