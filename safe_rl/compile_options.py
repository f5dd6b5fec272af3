"""How safe_rl compiles, defined once: the inductor options that depend on the device a graph runs
on, how many compiles one function may keep, and what a compile that fails raises."""

from __future__ import annotations

import torch


def host_wrapper_options(device: torch.device | str | None, *, loop: bool = False) -> dict:
    """On the CPU, inductor's C++ wrapper (``cpp_wrapper``): the code that calls a graph's kernels
    is C++ rather than Python, measurably cheaper per call with the same kernels and numbers
    (``python benchmarks/step_breakdown.py``). Elsewhere nothing: it is measured on the CPU only.
    ``None`` is the CPU (a TorchRL env without a device).

    Nothing either for a graph with a ``torch.while_loop`` in it (``loop=True``: the compiled
    Dormand–Prince interval, alone or traced into the training step): there the C++ wrapper
    crashes the process on some systems' code (the double integrator's ``L``, an ``einsum``,
    inside the loop's body, with torch 2.13; ``tests/test_integration.py`` runs every system's
    compiled interval), and the Python wrapper runs the same kernels.

    Examples:
        >>> host_wrapper_options("cpu"), host_wrapper_options("cuda:0"), host_wrapper_options("cpu", loop=True)
        ({'cpp_wrapper': True}, {}, {})
    """
    cpu = device is None or torch.device(device).type == "cpu"
    return {"cpp_wrapper": True} if cpu and not loop else {}


#: compiles of one function the process may keep (each lane count or system is a static graph of
#: the same code: past the limit a whole-graph compile fails rather than falling back)
RECOMPILE_LIMIT = 64

#: what a ``torch.compile`` that cannot compile a whole graph raises at its call (before anything
#: runs): a graph break under ``fullgraph=True``, a failed trace, the recompile limit reached
COMPILE_FAILURES = (torch._dynamo.exc.TorchDynamoException, torch._dynamo.exc.FailOnRecompileLimitHit)


def compile_failure(err: BaseException) -> str:
    """``type: first line`` of a :data:`COMPILE_FAILURES` error, for a one-line warning.

    Examples:
        >>> compile_failure(torch._dynamo.exc.Unsupported("graph break\\nmore detail"))
        'Unsupported: graph break'
    """
    return f"{type(err).__name__}: {(str(err).strip().splitlines() or [type(err).__name__])[0]}"
