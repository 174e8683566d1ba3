"""Speed: ``throughput`` (per angle-step, against numba and solve_ivp), ``cost`` (accurate
against naive on the driver path), ``scaling`` (cost against N), ``devices`` (a sweep across
device counts), ``compile_time``, ``grad_memory``, ``implicit`` (explicit RK4 against the
semi-implicit scheme), ``numba_ref`` (the hand-written numba loop ``throughput`` compares with)."""
