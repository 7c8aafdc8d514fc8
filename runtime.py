"""What keeps a run of nerf_single.py alive, beside the NeRF: the processes torchrun starts agreeing on
each decision, an exception on one stopping all of them at one point with the newest checkpoint saved,
signals that stop training after a step, files written whole, and the exit code that says how it ended.

nerf_single.py uses it through a few names: `phase` around each part of the loop (a step, an evaluation,
the log), `together` around the part of a step before its gradients' all-reduce, `agree` for a decision
all processes take, `shared` for work they divide, `stop_signals`, `write_atomic`, `log`, and `command`
around the whole program. Nothing here is NeRF; none of the maths calls it."""

import contextlib
import gc
import os
import pathlib
import re
import signal
import sys
import threading
import time
import traceback

import torch
from torch import distributed
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm


# ----------------------------------------------------------------------------- how a run ends
class UserError(Exception):
    """Bad input from the user: reported as one line, exit code 2, no traceback."""

    code = 2


class RunError(RuntimeError):
    """Training cannot go on (out of memory, a failing evaluation or video, a full disk): exit 1.
    `agreed`: every process raised it at the same point (the first alone says it)."""

    code = 1

    def __init__(self, message, agreed=False):
        super().__init__(message)
        self.agreed = agreed


class NonFiniteError(RunError):
    """Non-finite numbers in the loss, the gradients or the weights: nothing of them is saved."""


class Stopped(Exception):
    """A signal (SIGINT, SIGTERM, SIGHUP; SIGPIPE for a closed output) stopped training after a step,
    with a checkpoint: exit 128 + signal."""

    def __init__(self, signum, message):
        super().__init__(message)
        self.code = 128 + signum


BUG = 3  # the exit code of an exception none of the above: a bug, with its traceback
FINITE, OVERFLOW = "the last checkpoint on disk is finite", "try --precision fp32 or a lower --lr"


# ----------------------------------------------------------------------------- processes (torchrun)
def under_torchrun():
    return distributed.is_initialized()


def rank():
    """This process's number among those torchrun started (0 without it): the first writes the files."""
    return distributed.get_rank() if distributed.is_initialized() else 0


def world_size():
    return distributed.get_world_size() if distributed.is_initialized() else 1


def parallel(model, device):
    """The networks a step calls: under torchrun, DDP wrappers that average the gradients."""
    if world_size() == 1:
        return model
    device_ids = [device.index] if device.type == "cuda" else None
    return {k: DistributedDataParallel(net, device_ids) for k, net in model.items()}


def agree(values, device):
    """Each value's largest over all processes (ints), so that all take the same decision."""
    values = torch.tensor(values, dtype=torch.float32, device=device)
    if distributed.is_initialized():
        distributed.all_reduce(values, op=distributed.ReduceOp.MAX)
    return [int(v) for v in values.tolist()]


def summed_shares(fn, items, out):
    """fn of every world-th of `items` on each process, written into `out` (zeros, one row an item),
    then summed over the processes: every process holds every result."""
    out[rank() :: world_size()] = fn(items[rank() :: world_size()])
    if world_size() > 1:
        distributed.all_reduce(out)
    return out


def largest(tensor):
    """tensor, in place, the elementwise largest of all processes' (what every process saw)."""
    if world_size() > 1:
        distributed.all_reduce(tensor, distributed.ReduceOp.MAX)
    return tensor


def from_first(value):
    """The first process's value, on every process."""
    values = [value]
    if world_size() > 1:
        distributed.broadcast_object_list(values, src=0)
    return values[0]


class Failed(Exception):
    """An exception of process `rank` that every process learnt of at the same point, so that all can
    take part in what follows (a checkpoint). `error` is the exception itself, on its own process."""

    def __init__(self, rank, cause, kind, error=None):
        super().__init__(cause)
        self.rank, self.cause, self.kind, self.error = rank, cause, kind, error


def failure(error, not_finite=()):
    """What the other processes learn of this one's exception (None: it has none): its rank, the
    cause in a line, and its kind (exceptions of the classes `not_finite` are "not finite")."""
    if error is None:
        return None
    kind = "out of memory" if out_of_memory(error) else "not finite" if isinstance(error, not_finite) else "error"
    return rank(), f"{type(error).__name__}: {first_line(error)}", kind


def gathered(mine):
    """Every process's `mine` (picklable), in rank order, on all."""
    parts = [mine] * world_size()
    if world_size() > 1:
        distributed.all_gather_object(parts, mine)
    return parts


def raise_together(failures, error):
    """On every process, Failed for the first of `failures` (those of all processes, gathered)."""
    first, cause, kind = next(f for f in failures if f is not None)
    raise Failed(first, cause, kind, error if first == rank() else None) from error


def shared(items, fn, until=None):
    """fn of each item, every process doing every world-th one; the results in order, on all. With `until` (a
    time.monotonic() reading), a process leaves the rest of its share once the next item would end past it, by the
    mean time of those it did (one at least): the items done, in order. An exception on one process is raised on
    all (Failed), once each has done its share."""
    mine, error, start = [], None, time.monotonic()
    try:
        for x in items[rank() :: world_size()]:
            now = time.monotonic()
            if until is not None and mine and now + (now - start) / len(mine) > until:
                break
            mine.append(fn(x))
    except Exception as e:
        mine, error = None, e
    parts = gathered((mine, failure(error)))
    if any(f is not None for _, f in parts):
        raise_together([f for _, f in parts], error)
    world = world_size()
    return [parts[k % world][0][k // world] for k in range(len(items)) if k // world < len(parts[k % world][0])]


@contextlib.contextmanager
def together(device, not_finite=()):
    """Work that a collective follows (a step's forward, before the gradients' all-reduce): an exception
    in it is this process's alone until every process has learnt whether one failed; then all raise Failed."""
    error = None
    try:
        yield
    except Exception as e:
        error = e
    if agree([error is not None], device)[0]:
        raise_together(gathered(failure(error, not_finite)), error)


def lost_peer(e):
    """A collective failed because another process ended (whose own line says why)."""
    return distributed.is_initialized() and (isinstance(e, distributed.DistError) or "by peer" in str(e))


def out_of_memory(e):
    messages = ("out of memory", "can't allocate memory")
    return isinstance(e, (torch.OutOfMemoryError, MemoryError)) or any(m in str(e) for m in messages)


def first_line(e):
    return (str(e).splitlines() or [""])[0]


# ----------------------------------------------------------------------------- the phases of a run
@contextlib.contextmanager
def phase(run, what, lower=None, step=False):
    """Training's phase `what`: an exception in it stops the run with a RunError, after saving what was
    not saved yet (run.save_unsaved(); run.it and run.hint() say where it stopped) where every process
    can take part: always on one process; under torchrun where all learnt of the exception together
    (Failed), not where the others wait in a collective. In a step (step=True), non-finite density is a
    NonFiniteError (nothing saved), and an exception other than running out of memory is a bug: raised
    as it is, with its traceback. `lower`: what bounds its memory."""
    try:
        yield
    except (RunError, Stopped):
        raise
    except BrokenPipeError:  # the output was closed (a pipe into head): stop in silence, saved
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        run.save_unsaved()
        raise Stopped(signal.SIGPIPE, "") from None
    except Failed as e:  # every process is here
        where = f" on process {e.rank}" if world_size() > 1 else ""
        if step and e.kind == "not finite":
            why = f"the network's density is not finite ({OVERFLOW}); {FINITE}"
            raise NonFiniteError(f"iteration {run.it + 1}: {what} failed{where}: {why}", agreed=True) from None
        run.save_unsaved()
        if step and e.kind == "error" and e.error is not None:
            raise e.error from None  # this process's bug, with its traceback
        why = f"out of memory: lower {lower}" if e.kind == "out of memory" else e.cause
        raise RunError(f"iteration {run.it}: {what} failed{where} ({why}){run.hint()}", agreed=True) from None
    except Exception as e:
        if lost_peer(e) or (step and not out_of_memory(e)):
            raise
        if world_size() == 1:
            run.save_unsaved()
        why = f"out of memory: lower {lower}" if out_of_memory(e) else f"{type(e).__name__}: {first_line(e)}"
        raise RunError(f"iteration {run.it}: {what} failed ({why}){run.hint()}") from e


STOP_SIGNALS = [signal.SIGINT, signal.SIGTERM] + [signal.SIGHUP] * hasattr(signal, "SIGHUP")


@contextlib.contextmanager
def stop_signals(stop):
    """SIGINT, SIGTERM, SIGHUP (a closed terminal): stop after this step (`stop` gets the signal); a second
    stops at once (not under torchrun)."""

    def ask(signum, frame):
        if stop and not distributed.is_initialized():
            raise KeyboardInterrupt
        stop.append(signum)
        if rank() == 0:  # os.write: a print could be the one this signal interrupted
            with contextlib.suppress(OSError):  # a closed terminal takes no more lines
                os.write(2, f"{signal.Signals(signum).name}: stopping after this step, with a checkpoint\n".encode())

    on_main = threading.current_thread() is threading.main_thread()  # signals reach the main thread only
    old = {sig: signal.signal(sig, ask) for sig in STOP_SIGNALS} if on_main else {}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def command(body, user_errors=()):
    """body() as the whole program: its exit code, and how it ended in one line on stderr. Under torchrun,
    join the process group first (and leave it at the end, unless the caller had joined it). `user_errors`:
    more exception classes that are the user's (a scene that cannot be read)."""
    joins = "RANK" in os.environ and not distributed.is_initialized()
    if joins:
        distributed.init_process_group("cpu:gloo,cuda:nccl" if distributed.is_nccl_available() else "gloo")
    me = rank()
    try:
        body()
        return 0
    except (UserError, RunError, Stopped, *user_errors) as e:
        if me == 0 or isinstance(e, RunError) and not e.agreed:  # an outcome all agreed on is said once
            process = f"process {me}: " if me else ""
            what = "stopped" if isinstance(e, Stopped) else "error"
            what += f": {process}training stopped" if isinstance(e, RunError) else ""
            if str(e):  # a closed output (SIGPIPE) stops in silence
                print(f"{what}: {e}", file=sys.stderr)
        return getattr(e, "code", UserError.code)
    except Exception as e:
        if lost_peer(e):  # another process ended and said why: this one follows it
            print(f"error: process {me}: training stopped: another process ended ({first_line(e)})", file=sys.stderr)
            return RunError.code
        traceback.print_exc()  # a bug: its traceback, and a code of its own
        return BUG
    finally:
        if joins:  # runs held in reference cycles go now, while the group lives: gloo's threads abort at exit
            gc.collect()
            distributed.destroy_process_group()


# ----------------------------------------------------------------------------- files and the log
def log(text):
    if rank() == 0:  # one log for all processes
        tqdm.write(text)  # above the progress bar, if there is one
        sys.stdout.flush()  # a log file or a cluster job's output shows each line when it is written


def write_atomic(path, write):
    """write(tmp) to a temporary beside path (its name holds the process id, never shared, and keeps
    path's ending, which image and video writers read), synced, then renamed over path: a crash leaves
    the old file or the new, never half of one."""
    folder, (stem, ending) = os.path.dirname(path) or ".", os.path.splitext(os.path.basename(path))
    tmp = os.path.join(folder, f".{stem}.{os.getpid()}.tmp{ending}")
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    if hasattr(os, "O_DIRECTORY"):  # the rename itself is on disk once the folder is
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
        os.fsync(fd)
        os.close(fd)


def write_text(path, text):
    write_atomic(path, lambda tmp: pathlib.Path(tmp).write_text(text))


def remove_stale_temporaries(folder):
    """The temporaries that killed processes left behind (their id no longer runs)."""
    for name in os.listdir(folder):
        pid = re.fullmatch(r"\..*\.(\d+)\.tmp(\.\w+)?", name)
        if pid and int(pid[1]) != os.getpid():
            try:
                os.kill(int(pid[1]), 0)
            except ProcessLookupError:
                os.remove(os.path.join(folder, name))
            except PermissionError:  # alive, another user's
                pass


def new_folder(parent, name):
    """parent/name, or name_2, name_3, ...: the first that is not there yet, made."""
    for k in range(1, sys.maxsize):
        with contextlib.suppress(FileExistsError):
            os.makedirs(path := os.path.join(parent, name if k == 1 else f"{name}_{k}"))
            return path
