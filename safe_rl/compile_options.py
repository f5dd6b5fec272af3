"""The one definition of the inductor options that depend on the device a graph runs on."""

from __future__ import annotations

import torch


def host_wrapper_options(device: torch.device | str | None) -> dict:
    """On the CPU, inductor's C++ wrapper (``cpp_wrapper``): the code that calls a graph's kernels
    (and runs a ``while_loop`` in the graph) is C++ rather than Python, measurably cheaper per
    call with the same kernels and numbers (``python benchmarks/step_breakdown.py``). Elsewhere
    nothing: it is measured on the CPU only. ``None`` is the CPU (a TorchRL env without a device).

    Examples:
        >>> host_wrapper_options("cpu"), host_wrapper_options("cuda:0")
        ({'cpp_wrapper': True}, {})
    """
    cpu = device is None or torch.device(device).type == "cpu"
    return {"cpp_wrapper": True} if cpu else {}
