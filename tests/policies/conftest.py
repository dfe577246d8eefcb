import pytest
import torch


@pytest.fixture(autouse=True)
def one_torch_thread():
    """One thread: tiny tensors gain nothing from two, and on a busy 2-core machine a second
    OpenMP thread that is descheduled stalls every op (100x slower)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
