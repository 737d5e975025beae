"""common.memory: the allocator keeps freed buffers, so a repeated step stops faulting in new pages."""
import os
import subprocess
import sys
import textwrap

import pytest

from dbmm_rl.common import app, memory

GLIBC = sys.platform.startswith("linux") and os.confstr("CS_GNU_LIBC_VERSION") is not None

# a "step": eight ~2 MiB buffers alive together, then freed (as the recursion's per-step buffers)
_STEPS = textwrap.dedent("""
    import resource, sys
    import numpy as np
    if sys.argv[1] == "kept":
        from dbmm_rl.common.memory import keep_freed_memory
        assert keep_freed_memory()
    def step():
        bufs = [np.ones((100, 50, 100 + i), np.float32) for i in range(8)]
        del bufs
    step()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        step()
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
""")


def _page_faults(mode: str) -> int:
    env = {k: v for k, v in os.environ.items() if not (k.startswith("MALLOC_") or k == "GLIBC_TUNABLES")}
    out = subprocess.run([sys.executable, "-c", _STEPS, mode], env=env, capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


@pytest.mark.skipif(not GLIBC, reason="mallopt settings are glibc's")
def test_kept_memory_stops_the_page_faults_of_repeated_steps():
    # 20 steps of 8 × 2 MiB: with glibc's defaults each step maps fresh pages (~3500 faults a
    # step measured here); with the memory kept the freed blocks are reused
    default, kept = _page_faults("default"), _page_faults("kept")
    assert kept <= 200, kept
    assert default >= 20 * 500, default


def test_the_users_own_malloc_settings_win(monkeypatch):
    monkeypatch.setenv("MALLOC_ARENA_MAX", "2")
    assert memory.keep_freed_memory() is False


def test_bad_settings_name_the_argument():
    with pytest.raises(ValueError, match="trim_threshold: expected a non-negative number of bytes, got -1"):
        memory.keep_freed_memory(trim_threshold=-1)


def test_every_command_keeps_freed_memory_before_it_runs(monkeypatch, tmp_path):
    import dbmm_rl.decisions.solve  # noqa: F401  (registers the schema of conf/solve.yaml)

    calls = []
    monkeypatch.setattr(app, "keep_freed_memory", lambda: calls.append(True) or True)

    ran = []

    @app.hydra_app("solve", "dbmm-demo")
    def main(cfg):
        ran.append(calls[:])  # what had happened before the task started

    monkeypatch.setattr(sys, "argv", ["dbmm-demo", f"hydra.run.dir={tmp_path}", "hydra.output_subdir=null"])
    main()
    assert ran == [[True]]
    calls.clear()
    main({"passthrough": 1})  # called from Python with a config: the caller's process, untouched
    assert ran[-1] == [] and calls == []
