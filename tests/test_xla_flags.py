import os
import subprocess
import sys

import jax.numpy as jnp

from diffproj import _xla


def test_flags_were_applied_by_conftest_and_are_not_reapplied_later(monkeypatch):
    jnp.zeros(1).block_until_ready()  # the backend is running now
    assert all(f.split("=")[0] in os.environ.get("XLA_FLAGS", "") for f in _xla.CPU_FLAGS)
    monkeypatch.setenv("XLA_FLAGS", "")
    assert _xla.configure_cpu() is False  # too late: XLA has read its flags
    assert os.environ["XLA_FLAGS"] == ""


def test_opt_out(monkeypatch):
    monkeypatch.setenv("DIFFPROJ_KEEP_XLA_FLAGS", "1")
    monkeypatch.setenv("XLA_FLAGS", "--something")
    assert _xla.configure_cpu() is False
    assert os.environ["XLA_FLAGS"] == "--something"


def test_import_changes_nothing_and_configure_cpu_asks_for_the_devices():
    """``import diffproj`` (and every module under it) leaves XLA_FLAGS alone and starts no
    backend; ``configure_cpu(3)`` then gives JAX three host devices."""
    code = ("import os, diffproj, diffproj.cli, diffproj.planners, diffproj.sim, diffproj.bench, diffproj.learn\n"
            "from jax._src import xla_bridge\n"
            "assert os.environ.get('XLA_FLAGS', '') == '', os.environ.get('XLA_FLAGS')\n"
            "assert not xla_bridge.backends_are_initialized()\n"
            "assert diffproj.configure_cpu(3)\n"
            "import jax\n"
            "print(jax.local_device_count())\n")
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "DIFFPROJ_KEEP_XLA_FLAGS",
                                                           "DIFFPROJ_CPU_DEVICES")}
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "3"


def test_command_line_tools_ask_for_the_cpu_settings(monkeypatch):
    """diffproj's and compare's ``main`` call ``configure_cpu`` before parsing anything."""
    import pytest

    import diffproj
    import diffproj.cli
    import reference.compare

    calls = []
    monkeypatch.setattr(diffproj.cli, "configure_cpu", lambda *a: calls.append("cli"))
    monkeypatch.setattr(diffproj, "configure_cpu", lambda *a: calls.append("compare"))
    for main in (diffproj.cli.main, reference.compare.main):
        with pytest.raises(SystemExit):
            main(["--help"])
    assert calls == ["cli", "compare"]
