"""A CPU tensor that stands for one on a GPU: any operation that would read its values back to
the host (and so make the host wait for the GPU) raises :class:`DeviceRead`.

The reads caught are those that synchronise on CUDA: ``item`` / ``tolist`` / ``cpu`` /
``numpy`` / ``__array__``, ``bool`` / ``int`` / ``float`` / ``index`` and printing of a value,
``.to("cpu")``, and the operations whose output size depends on the values (``nonzero``,
``unique``, ``unique_consecutive``, ``masked_select``, ``bincount``, ``repeat_interleave``
without ``output_size``, indexing with a boolean mask, one-argument ``where``), plus
``equal`` / ``allclose``. Results of operations on a :class:`DeviceTensor` are device tensors
too, so a whole forward and loss stay marked. ``with DeviceTensor.reading():`` allows reads
(the places meant to read, e.g. the training loop's periodic read of its step values).
"""

from __future__ import annotations

from contextlib import contextmanager

import torch

READS = {"item", "tolist", "cpu", "numpy", "__array__", "__bool__", "__int__", "__float__", "__index__",
         "__repr__", "__format__", "nonzero", "argwhere", "unique", "unique_consecutive", "masked_select",
         "bincount", "equal", "allclose"}


class DeviceRead(AssertionError):
    """A device tensor's values were read on the host."""


def _is_cpu(device) -> bool:
    return device is not None and not isinstance(device, torch.dtype) and torch.device(device).type == "cpu"


def _reads(name: str, args: tuple, kwargs: dict) -> bool:
    if name in READS:
        return True
    if name == "to":  # .to("cpu") / .to(device="cpu"); a dtype conversion is not a read
        targets = [a for a in args[1:] if isinstance(a, (str, torch.device))] + [kwargs.get("device")]
        return any(_is_cpu(t) for t in targets if t is not None)
    if name == "repeat_interleave":
        return isinstance(args[1] if len(args) > 1 else kwargs.get("repeats"), torch.Tensor) and \
            kwargs.get("output_size") is None
    if name == "where":
        return len(args) + len(kwargs) == 1
    if name == "__getitem__":
        index = args[1] if len(args) > 1 else None
        items = index if isinstance(index, tuple) else (index,)
        return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in items)
    return False


class DeviceTensor(torch.Tensor):
    reads_allowed = False

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        if not cls.reads_allowed and _reads(name, args, kwargs):
            raise DeviceRead(f"{name} reads a device tensor's values on the host")
        return super().__torch_function__(func, types, args, kwargs)

    @classmethod
    @contextmanager
    def reading(cls):
        before, cls.reads_allowed = cls.reads_allowed, True
        try:
            yield
        finally:
            cls.reads_allowed = before


def on_device(tensor: torch.Tensor) -> DeviceTensor:
    """``tensor`` marked as a device tensor (the same storage)."""
    return tensor.as_subclass(DeviceTensor)
