"""Tools for whoever works on the C kernels or the test suite, not for a user measuring a CPU:
the correlation kernel alone with chosen tiles (``bench_kernel_tiles``), the int16 kernel against
fp32 (``bench_int16``), an FMA loop's rate (``fma_loop.c``) and the flaky-test counter
(``loop_tests.py``, run as a file)."""
