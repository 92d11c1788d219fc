"""`single_thread`: nested and concurrent blocks restore torch's thread count."""

import threading

import torch

from handvla.model.dit_layers import single_thread

CPU = torch.device("cpu")


def test_single_thread_restores_the_count_when_nested_and_concurrent():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with single_thread(CPU):
            assert torch.get_num_threads() == 1
            with single_thread(CPU):
                assert torch.get_num_threads() == 1
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        inside, release = threading.Barrier(3), threading.Event()

        def block():
            with single_thread(CPU):
                inside.wait(10)
                release.wait(10)

        threads = [threading.Thread(target=block) for _ in range(2)]
        for t in threads:
            t.start()
        inside.wait(10)  # both blocks open at once
        release.set()
        for t in threads:
            t.join(10)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
