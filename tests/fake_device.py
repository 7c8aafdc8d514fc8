"""A CUDA GPU or a Mac's MPS on a CPU-only machine, to find the bugs that only another device shows.

    with FakeDevice("cuda"):   # or "mps"
        ...                    # the program as it would run there

Inside, torch says the device is there, and a tensor moved to it or made on it is an OnDevice: a CPU
tensor inside, which says it is on the device (x.device is cuda:0). Every op runs on the CPU tensors
inside, and fails as the device would (DeviceMismatch) where it mixes device tensors with CPU ones,
except where PyTorch allows it: CPU scalars (0-dim tensors), copies between devices, and CPU indices into
a device tensor (the reverse, a CPU tensor indexed by device indices, fails). On "mps", a float64 tensor
on the device fails too: MPS has none. Autograd, optimisers and data-dependent shapes (masks, nonzero)
work, since the numbers are real.

It cannot see what the device alone does: its kernels, memory and speed, CUDA's fp16 autocast (the
tests run fp32 inside), asynchronous errors, or code that compares devices by hand instead of mixing them.
To PyTorch's C++ core the device is PyTorch's spare backend (PrivateUse1, named "fakegpu" here), whose
guards work on any build; only Python sees the name cuda or mps.
"""

import pytest
import torch
import torch.utils.backend_registration as backend_registration
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten, tree_map

aten = torch.ops.aten
BACKEND = "fakegpu"  # the spare backend's name: once set, it stays for the process
# ops that take CPU tensors beside device ones in PyTorch: copies between devices
CROSS_DEVICE = {aten.copy_.default, aten._to_copy.default, aten._copy_from.default, aten._copy_from_and_resize.default}
# ops whose indices (argument 1) may stay on the CPU while the tensor indexed is on the device
INDEXING = {aten.index.Tensor, aten.index_put.default, aten.index_put_.default, aten._index_put_impl_.default}


class DeviceMismatch(RuntimeError):
    """What CUDA or MPS would raise: tensors of two devices in one op, or float64 on MPS."""


class OnDevice(torch.Tensor):
    """A tensor on the fake device: `elem`, the CPU tensor that holds its numbers; `device` says which
    device it fakes (cuda:0 or mps:0)."""

    __torch_function__ = torch._C._disabled_torch_function_impl

    @staticmethod
    def __new__(cls, elem, device):
        r = torch.Tensor._make_wrapper_subclass(
            cls, elem.shape, strides=elem.stride(), storage_offset=elem.storage_offset(), dtype=elem.dtype,
            layout=elem.layout, device=BACKEND, requires_grad=elem.requires_grad,
        )  # fmt: skip
        r.elem, r.fake = elem.detach(), device
        return r

    @property
    def device(self):
        return self.fake

    def __repr__(self):
        return f"OnDevice({self.elem!r}, device={self.fake})"

    def __reduce_ex__(self, protocol):  # saved as its CPU tensor: what torch.load(map_location="cpu") gives back
        return self.elem.__reduce_ex__(protocol)

    @classmethod
    def __torch_dispatch__(cls, func, types, args=(), kwargs=None):
        raise RuntimeError(f"{func} on a fake device's tensor outside FakeDevice")


def on_device(x, device):
    """x is a tensor on the fake device of that type (cuda or mps)."""
    return isinstance(x, OnDevice) and x.device.type == device


class _Dispatch(TorchDispatchMode):
    """Every op: the device's tensors unwrapped, the devices checked, the op run on the CPU, outputs wrapped."""

    def __init__(self, device):
        super().__init__()
        self.device = device

    def is_ours(self, device):
        return device is not None and torch.device(device).type in (self.device.type, BACKEND)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        to_device, asked = self.is_ours(kwargs.get("device")), kwargs.get("device")
        if to_device:
            kwargs["device"] = torch.device("cpu")
        elif not any(isinstance(x, OnDevice) for x in tree_flatten((args, kwargs))[0]):
            return func(*args, **kwargs)  # CPU work
        if func not in CROSS_DEVICE:
            self.check(func, args, kwargs)
        inner = tree_map(lambda x: x.elem if isinstance(x, OnDevice) else x, (args, kwargs))
        out = func(*inner[0], **inner[1])
        if asked is not None and not to_device:  # moved off the device
            return out
        if self.device.type == "mps" and any(
            isinstance(x, torch.Tensor) and x.dtype == torch.float64 for x in tree_flatten(out)[0]
        ):
            raise DeviceMismatch(f"{func}: a float64 tensor on mps, which has no float64")
        first = args[0] if args else None

        def wrap(x):
            if not isinstance(x, torch.Tensor):
                return x
            if isinstance(first, OnDevice) and x is inner[0][0]:  # an in-place op returns its own tensor
                return first
            return OnDevice(x, self.device)

        return tree_map(wrap, out)

    def check(self, func, args, kwargs):
        """The devices' rule: one device an op, CPU scalars allowed; indices may stay on the CPU."""
        if func in INDEXING:
            indexed = args[0]
            if not isinstance(indexed, OnDevice) and indexed.dim() > 0:
                raise DeviceMismatch(f"{func}: a CPU tensor {tuple(indexed.shape)} indexed by {self.device} indices")
            args = (indexed, *args[2:])
        cpu = [x for x in tree_flatten((args, kwargs))[0] if type(x) in (torch.Tensor, torch.nn.Parameter)]
        cpu = [x for x in cpu if x.dim() > 0]
        if cpu:
            raise DeviceMismatch(f"{func}: {self.device} tensors with a CPU tensor {tuple(cpu[0].shape)}")


class _Functions(TorchFunctionMode):
    """What PyTorch's Python bindings would send to the real device (and fail on): moves and factories."""

    def __init__(self, device):
        super().__init__()
        self.device = device

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        if func is torch.Tensor.to:
            device, dtype = torch._C._nn._parse_to(*args[1:], **kwargs)[:2]
            x = args[0]
            if device is not None and device.type == self.device.type:
                if isinstance(x, OnDevice) and dtype in (None, x.dtype):
                    return x  # as .to does: nothing to change, the tensor itself
                return aten._to_copy.default(x, dtype=dtype or x.dtype, device=torch.device(BACKEND))  # autograd's
        elif kwargs.get("device") is not None and torch.device(kwargs["device"]).type == self.device.type:
            kwargs["device"] = "cpu"  # made on the CPU (torch.tensor's data bypasses the modes), then moved
            out = func(*args, **kwargs)
            move = lambda x: (
                aten._to_copy.default(x, device=torch.device(BACKEND)) if isinstance(x, torch.Tensor) else x
            )
            return tree_map(move, out)
        elif func is torch.Tensor.tolist and isinstance(args[0], OnDevice):  # as the device's: through the CPU
            return aten._to_copy.default(args[0], device=torch.device("cpu")).tolist()
        elif func is torch.Tensor.numpy and isinstance(args[0], OnDevice):
            raise TypeError(f"can't convert {args[0].device} device type tensor to numpy: use .cpu() first")
        return func(*args, **kwargs)


class CPUGenerator(torch.Generator):
    """torch.Generator(device) of any device: the fake device's draws are made on the CPU."""

    def __new__(cls, device="cpu"):
        return super().__new__(cls, "cpu")

    def __init__(self, device="cpu"):
        pass


class FakeDevice:
    """The context in which `device` ("cuda" or "mps") is there: torch's availability, synchronisation,
    random states and generators patched, autograd on one thread, and the two modes above."""

    def __init__(self, device):
        self.device, self.patch = torch.device(device, 0), pytest.MonkeyPatch()

    def __enter__(self):
        if backend_registration._privateuse1_backend_name != BACKEND:
            backend_registration._setup_privateuseone_for_python_backend(BACKEND)
        kind, patch = self.device.type, self.patch
        module = getattr(torch, kind)
        patch.setattr(torch.cuda if kind == "cuda" else torch.backends.mps, "is_available", lambda: True)
        patch.setattr(module, "synchronize", lambda *a: None)
        patch.setattr(module, "get_rng_state", lambda *a: torch.get_rng_state())
        patch.setattr(module, "set_rng_state", lambda *a: None)
        patch.setattr(torch, "Generator", CPUGenerator)
        if kind == "cuda":  # one GPU, with 8 of its 16 GiB free
            patch.setattr(torch.cuda, "device_count", lambda: 1)
            patch.setattr(torch.cuda, "mem_get_info", lambda *a: (8 << 30, 16 << 30))
        self.swap = torch.__future__.get_swap_module_params_on_conversion()
        torch.__future__.set_swap_module_params_on_conversion(True)  # module.to(device): its parameters OnDevice
        # the engine's device threads would need a real device; on one thread the modes below see the backward too
        self.contexts = [torch.autograd.set_multithreading_enabled(False), _Functions(self.device),
                         _Dispatch(self.device)]  # fmt: skip
        for c in self.contexts:
            c.__enter__()
        return self

    def __exit__(self, *exc):
        for c in reversed(self.contexts):
            c.__exit__(*exc)
        torch.__future__.set_swap_module_params_on_conversion(self.swap)
        self.patch.undo()


def tensors_of(obj, where="run", seen=None):
    """(where, tensor) for every tensor reachable from obj: its attributes, dicts, lists, tuples, modules
    (parameters and buffers) and optimisers (their state)."""
    seen = set() if seen is None else seen
    if id(obj) in seen or isinstance(obj, (str, bytes, int, float, bool, type(None), torch.device, torch.dtype)):
        return
    seen.add(id(obj))
    if isinstance(obj, torch.Tensor):
        yield where, obj
    elif isinstance(obj, torch.nn.Module):
        for name, t in [*obj.named_parameters(), *obj.named_buffers()]:
            yield f"{where}.{name}", t
    elif isinstance(obj, torch.optim.Optimizer):
        yield from tensors_of(obj.state_dict()["state"], f"{where}.state", seen)
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from tensors_of(v, f"{where}[{k!r}]", seen)
    elif isinstance(obj, (list, tuple)):
        names = getattr(obj, "_fields", range(len(obj)))
        for name, v in zip(names, obj):
            yield from tensors_of(v, f"{where}.{name}" if hasattr(obj, "_fields") else f"{where}[{name}]", seen)
    elif hasattr(obj, "__dict__"):
        for k, v in vars(obj).items():
            yield from tensors_of(v, f"{where}.{k}", seen)
