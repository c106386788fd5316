"""`python -m khepera_rhc.solver_cache`: compile the `ipm` solver into numba's on-disk cache now.

The quick start runs it right after `pip install`, so that the first run loads the compiled solver
instead of compiling it in its offline stage (which it would otherwise do once, with a message).
"""

from __future__ import annotations

import sys
import time

from khepera_rhc.errors import install_hint


def main() -> int:
    import numpy as np

    from khepera_rhc.controllers.rhc import RHCParams, numba_available, solve_offline, weights
    from khepera_rhc.params import robot_preset

    if not numba_available():
        print(f"numba is not installed: rhc uses Clarabel ({install_hint('numba')})", file=sys.stderr)
        return 1
    from khepera_rhc.controllers import ipm

    tick = time.perf_counter()
    robot, params = robot_preset("khepera4"), RHCParams()
    ipm.warm_up(weights(robot, params))
    solve_offline(robot, params, np.array([-0.6, 0.0]))  # its certificate calls lmi23's compiled block test
    print(f"ipm solver ready in numba's cache ({time.perf_counter() - tick:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
