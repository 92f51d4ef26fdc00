"""Block-env tests: MJX on the CPU needs a 1-thread PJRT pool with jaxlib 0.10.2.

With the default pool (one thread per core) batched MJX steps deadlocked in the batched Cholesky
on a 2-core machine (issue #7). ``PJRT_NPROC`` is read when JAX's CPU client starts, so it only
takes effect here if nothing imported (and used) JAX before this file; the suite-wide setting
belongs in tests/conftest.py.
"""

import os
import sys

if "jax" not in sys.modules:
    os.environ.setdefault("PJRT_NPROC", "1")
