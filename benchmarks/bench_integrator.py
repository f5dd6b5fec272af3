"""Cost of one compiled RK4 interval: state as columns (fused) against the adapted (N, n) form.

Both integrate the pendulum's closed loop over 0.25 s with 40 substeps in compiled chunks, on
the same lanes and parameters, in the same process; the script prints the per-interval times,
their ratio, the first-call (compile) times and the largest difference between the two results.
Half the lanes start next to the goal so the entry refinement is exercised.

    python benchmarks/bench_integrator.py [--lanes 20] [--chunk 10] [--calls 300]
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from safe_rl.integration import Integrator
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems import Pendulum


def _lanes(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    x = torch.stack([torch.rand(n, generator=gen) * 2 * math.pi - math.pi, torch.rand(n, generator=gen) * 4 - 2], -1)
    x = x.double()
    x[: n // 2] = torch.tensor([0.0035, -0.011], dtype=torch.float64)  # enters G1 inside the interval
    w = (torch.rand(n, 1, generator=gen) * 0.4 + 0.02).double()
    return x, w


def _time(integ: Integrator, x, w, calls: int) -> tuple[float, float, torch.Tensor]:
    start = time.perf_counter()
    first = integ(x, w)
    compile_s = time.perf_counter() - start
    for _ in range(10):
        integ(x, w)
    start = time.perf_counter()
    for _ in range(calls):
        integ(x, w)
    return compile_s, (time.perf_counter() - start) / calls * 1e3, first.x


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--lanes", type=int, default=20)
    parser.add_argument("--chunk", type=int, default=10)
    parser.add_argument("--calls", type=int, default=300)
    args = parser.parse_args()
    torch.set_num_threads(1)
    p = Pendulum()
    x, w = _lanes(args.lanes)
    cfg = IntegratorConfig(method="rk4", substeps=40, chunk=args.chunk, compile=True)
    tensor_form = Integrator(p.closed_loop_prepared, p.goal_event, 0.25, cfg, prepare=p.prepare_param)
    column_form = Integrator(p.closed_loop_prepared, p.goal_event, 0.25, cfg, prepare=p.prepare_param,
                             rhs_columns=p.closed_loop_columns, event_columns=p.goal_event_columns)
    c_tensor, ms_tensor, x_tensor = _time(tensor_form, x, w, args.calls)
    c_column, ms_column, x_column = _time(column_form, x, w, args.calls)
    print(f"rk4 x40, chunk {args.chunk}, {args.lanes} lanes, 1 thread, per 0.25 s interval:")
    print(f"  (N, n) form, adapted   {ms_tensor:7.3f} ms   (first call {c_tensor:6.1f} s)")
    print(f"  column form, fused     {ms_column:7.3f} ms   (first call {c_column:6.1f} s)")
    print(f"  ratio {ms_tensor / ms_column:.2f}x; max |difference| of the states {float((x_tensor - x_column).abs().max()):.2e}")


if __name__ == "__main__":
    main()
