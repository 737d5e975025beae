"""Suite-wide test settings."""
import pytest
import torch

from dbmm_rl.common.memory import keep_freed_memory


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    # The tensors in these tests are tiny: with 2 threads every op pays an OpenMP barrier, which
    # costs milliseconds when the 2 cores are shared (measured 5x idle to 50x loaded).
    n = torch.get_num_threads()
    keep_freed_memory()  # as every dbmm-* command does (dbmm_rl.common.memory)
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
