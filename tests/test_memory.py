"""Each job reports its own peak memory, not the high-water mark of the process running it."""

import numpy as np
import pytest

from framework.core.memory import peak_memory_is_per_job, peak_memory_mb, reset_peak_memory


def test_reset_forgets_an_earlier_jobs_peak():
    reset_peak_memory("cpu")
    if not peak_memory_is_per_job("cpu"):
        pytest.skip("this kernel cannot reset the RSS high-water mark (/proc/self/clear_refs)")
    big = np.ones(400 * 2**20 // 8)  # 400 MiB, touched, so resident
    during = peak_memory_mb("cpu")
    del big
    reset_peak_memory("cpu")
    after = peak_memory_mb("cpu")
    assert during - after > 300  # the next job does not inherit the 400 MiB
    small = np.ones(100 * 2**20 // 8)
    assert peak_memory_mb("cpu") >= after + 90  # and its own allocations still count
    del small
