import pytest


@pytest.fixture
def one_thread():
    """One torch thread: tiny ops on a shared 2-core machine with a second intra-op
    thread spin-wait behind other processes and run 10-40x slower, never faster."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
