"""CUDA graphs of the optimisation loops' iterations.

A tracking or mapping iteration issues some fifty launches (the pose, the projection, binning,
sort and compositing kernels, the loss, autograd's backward, Adam), each paid in host time:
Python, Warp's argument packing, torch's dispatch and autograd engine. On a fast GPU that host
time is as long as the GPU's work, and on a slow host longer, so the loop waits on the CPU.
``StepGraph`` captures one iteration, torch and Warp launches together, into a CUDA graph and
replays it: one launch per iteration, whatever the host.

A captured step replays the same launches on the same memory, so it must
- read and write only tensors and Warp arrays that keep their storage from call to call: the
  parameters and optimiser state, frame buffers refilled in place (``copy_``) between calls, result
  buffers written at a position held on the device;
- render with an ``IntersectionBudget`` whose buffers are shared (``run_with_budget``) and which has
  already calibrated (its first render counts on the host);
- not synchronise with the host (no ``.item()``, ``.tolist()``, ``bool(tensor)``: the loops read
  their results every few iterations, outside the step), and use a capturable optimiser
  (``stamics_warp.optim.adam``: its step counts on the device).
The first call runs eagerly (it allocates the buffers, Adam's state and the budget's capacity)
and is told so (``step(first=True)``: the place for host-side work such as input checks), the
second captures and replays, later ones replay. On the CPU, or with ``enabled=False``, every
call runs eagerly: the results are the same either way (tests/test_graphs.py).

A loop ``close()``s its graphs when it ends (the SLAM loop's mapping keeps its graphs from one
frame to the next instead, ``mapping.MappingGraphs``, and closes them when the map outgrows them),
because a long run captures a few graphs per frame and each holds memory in two places that
nothing else gives back:
- torch's caching allocator keeps a destroyed graph's private pool cached until
  ``torch.cuda.empty_cache()`` (or an out-of-memory in torch itself), out of Warp's reach
  (``stamics_warp.memory.release_cached`` empties it between frames once it holds 2 GiB unused or the
  device runs short);
- Warp frees what a step allocated inside an external capture (the backward's gradient arrays,
  the sort's scratch) only in deferred actions, which run in ``wp.synchronize*`` and at the end of
  a capture of its own, never after torch's: ``close()`` synchronises through Warp.
Without them, office0 (600x340) ran out of the H100's 80 GB at frame 280 (torch's cache), then,
with the cache emptied, at frame 600 (46 GB of CUDA graph memory and 28 GB of Warp's pool never
freed). With the Warp synchronisation all 2000 frames ran, CUDA graph memory at most 160 MiB and
Warp's pool at most 268 MiB (H100, docs/benchmarks.md).
"""
from __future__ import annotations

import functools
import warnings
from collections.abc import Callable

import torch
import warp as wp

from stamics_warp.render import warp_device


def can_replay(settings, budget) -> bool:
    """Whether a loop that renders with ``settings`` (RenderSettings) and ``budget``
    (IntersectionBudget or None) may replay its iterations: graphs on, and the renders' buffers
    shared by the budget (an exactly sized render reads its size on the host)."""
    return bool(settings.cuda_graphs) and budget is not None and budget.buffers is not None


@functools.lru_cache(maxsize=None)
def _capture_stream(device: torch.device) -> tuple[torch.cuda.Stream, wp.Stream]:
    """A side stream for captures (the legacy default stream cannot capture), as torch and Warp see it."""
    stream = torch.cuda.Stream(device=device)
    return stream, wp.stream_from_torch(stream)


def _end_failed_capture(device: torch.device, pool) -> None:
    """Tell torch's allocator that a failed capture is over.

    torch's ``capture_end`` raises on an invalidated capture before it ends the allocator's
    routing to the graph's pool (torch 2.11), and while the allocator believes a capture is
    under way ``torch.cuda.empty_cache()`` keeps every cached block: memory.release_cached would
    stop working for the rest of the process (seen on an H100 after the fallback test)."""
    index = wp.get_device(warp_device(device)).ordinal
    try:
        torch._C._cuda_endAllocateToPool(index, pool)
    except (AttributeError, RuntimeError):  # a torch that ends it itself on failure: it owns the pool too
        return
    torch._C._cuda_releasePool(index, pool)  # the graph never held it (no capture ended), so no one else frees it


def clear_optimiser_state(opt: torch.optim.Optimizer) -> None:
    """Zero an optimiser's state tensors in place (Adam: the step counts and moments), so a kept
    loop's next call starts as a fresh optimiser would, on the memory its graph replays over."""
    with torch.no_grad():
        for state in opt.state.values():
            for value in state.values():
                if isinstance(value, torch.Tensor):
                    value.zero_()


class StepGraph:
    """Runs ``step`` (one optimisation iteration) eagerly once, then as the replay of a CUDA graph.

    Args:
        step: the iteration, ``step(first)``: ``first`` is True on the first call only, the eager one
            that may synchronise; its results are left in place (see the module docstring).
        device: where it runs; graphs are used on CUDA only.
        enabled: False runs every call eagerly (for comparisons, or a step that cannot be captured).
    """

    def __init__(self, step: Callable[[bool], None], device: torch.device, enabled: bool = True):
        self._step = step
        self.device = torch.device(device)
        self.enabled = enabled and self.device.type == "cuda"
        self.replays = 0  # calls run from the graph (the tests check it)
        self._calls = 0
        self._graph: torch.cuda.CUDAGraph | None = None
        self._warp_graph = None  # keeps what Warp allocated during the capture alive with the graph

    def __call__(self) -> None:
        self._calls += 1
        if not self.enabled or self._calls == 1:
            self._step(self._calls == 1)
            return
        if self._graph is None and not self._capture():
            self._step(False)  # the capture failed (warned): eager from here on
            return
        self._graph.replay()
        self.replays += 1

    def close(self) -> None:
        """Destroy the graph now (an in-flight replay completes first), not when the garbage
        collector gets to it; a later call runs eagerly again, then recaptures."""
        had_graph = self._graph is not None
        if had_graph:
            self._graph.reset()
        self._graph = None
        self._warp_graph = None
        self._calls = 0
        if had_graph:
            # runs Warp's deferred frees: the destroyed graph's allocations, frees made during captures
            wp.synchronize_device(warp_device(self.device))

    def _capture(self) -> bool:
        torch_stream, warp_stream = _capture_stream(self.device)
        torch_stream.wait_stream(torch.cuda.current_stream(self.device))  # after the eager work before it
        graph = torch.cuda.CUDAGraph()
        pool = torch.cuda.graph_pool_handle()  # its id, to close it ourselves should the capture fail
        try:
            with torch.cuda.stream(torch_stream), wp.ScopedStream(warp_stream):
                graph.capture_begin(pool=pool)
                try:
                    wp.capture_begin(stream=warp_stream, external=True, force_module_load=False)
                    try:
                        self._step(False)
                    finally:
                        self._warp_graph = wp.capture_end(stream=warp_stream)
                finally:
                    graph.capture_end()
        except Exception as exc:  # noqa: BLE001  (any failure of the capture falls back to eager steps)
            warnings.warn(f"CUDA graph capture of an optimisation step failed ({type(exc).__name__}: {exc}); "
                          "running it eagerly (set render.cuda_graphs=false to skip the attempt)", RuntimeWarning,
                          stacklevel=3)
            self.enabled = False
            self._warp_graph = None
            _end_failed_capture(self.device, pool)
            torch.cuda.synchronize(self.device)
            return False
        torch.cuda.current_stream(self.device).wait_stream(torch_stream)
        self._graph = graph
        return True
