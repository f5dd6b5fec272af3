"""The one definition of the inductor options that depend on the device a graph runs on."""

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
