"""What surrounds the training loop: the device, the progress display, how a run stops.

``StopTraining`` (raised by an ``on_episode`` hook: a pruned trial) ends a run for good;
``Terminated`` is SIGTERM turned into an interrupt, so a terminated run ends KILLED with its
checkpoint kept, as after Ctrl-C; ``TrainingDiverged`` is a NaN or infinite loss.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite."""


class Terminated(KeyboardInterrupt):
    """SIGTERM reached a training run: it ends as an interrupt does (run KILLED, checkpoint
    kept, a tuning trial re-queued)."""


def interrupted_status(interrupt: KeyboardInterrupt) -> int:
    """The exit status of a command that ``interrupt`` stopped: 128 + its signal's number
    (130 for Ctrl-C, 143 for SIGTERM), as a shell reports a process that the signal killed."""
    return 128 + (signal.SIGTERM if isinstance(interrupt, Terminated) else signal.SIGINT)


class _Shield:
    """The main thread's place in ``uninterrupted`` blocks (only it receives signals, and
    the blocks change nothing elsewhere, so one instance serves)."""

    depth = 0  # how deep in ``uninterrupted`` blocks the main thread is
    pending: KeyboardInterrupt | None = None  # the interrupt that came while inside one
    raised: KeyboardInterrupt | None = None  # the interrupt raised under ``stop_signals``


_shield = _Shield()


def _interrupt(exc: KeyboardInterrupt) -> None:
    if _shield.depth:
        _shield.pending = _shield.pending or exc
        return
    _shield.raised = exc
    raise exc


def check_interrupted() -> None:
    """Raise again the interrupt that a signal raised under ``stop_signals``, if it did not
    end the block: Python drops an exception raised inside a garbage-collector callback or a
    ``__del__`` (e.g. SQLAlchemy's), and the loop would go on. Called once per loop step."""
    if _shield.raised is not None:
        raise _shield.raised


@contextlib.contextmanager
def stop_signals():
    """While inside, SIGTERM raises ``Terminated`` and Ctrl-C ``KeyboardInterrupt`` in the
    main thread, except inside an ``uninterrupted`` block, which they wait for. A SIGINT
    that was ignored (a job started in the background) stays ignored; elsewhere than in the
    main thread nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_sigterm(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: let the run end cleanly
        _interrupt(Terminated("terminated (SIGTERM)"))

    def on_sigint(signum, frame):
        _interrupt(KeyboardInterrupt())

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    previous_int = signal.getsignal(signal.SIGINT)
    if previous_int is signal.default_int_handler:
        signal.signal(signal.SIGINT, on_sigint)
    _shield.raised = None
    try:
        yield
    finally:
        _shield.raised = None
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)


@contextlib.contextmanager
def uninterrupted():
    """A block that Ctrl-C and SIGTERM (under ``stop_signals``) wait for: a store write is
    done whole. An interrupt raised inside SQLAlchemy's session code can leave its SQLite
    connection holding the write lock, and the run could then not be ended KILLED. Usable
    as a decorator; blocks nest; outside the main thread it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _shield.depth += 1
    try:
        yield
    finally:
        _shield.depth -= 1
        if not _shield.depth and _shield.pending is not None:
            exc, _shield.pending = _shield.pending, None
            _shield.raised = exc
            raise exc


class StopTraining(Exception):
    """Raised by an ``on_episode`` hook to end a run early for good (a pruned trial): the
    trainer logs the metrics it holds and ends the run KILLED, tagged with the reason."""


def resolve_device(name: str):
    """The torch device of ``name``; ``auto``: CUDA where torch sees a GPU, else the CPU."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device: cuda requested but torch sees no GPU")
    return torch.device(name)


# torch.cpu's (private) checks for bf16 arithmetic in hardware, read with getattr
CPU_BF16_CHECKS = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")


def native_bf16(device) -> bool:
    """Whether ``device`` does bf16 matrix maths in hardware: a CUDA GPU that supports it, or
    an x86 CPU with AMX or AVX512-BF16. Elsewhere torch emulates bf16 autocast: an update
    is 13-16x slower than in fp32 on an AVX2-only CPU (docs/measurements.md)."""
    import torch

    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return any(getattr(torch.cpu, name, lambda: False)() for name in CPU_BF16_CHECKS)


def cpu_name() -> str:
    """This machine's CPU as ``lscpu`` names it (``/proc/cpuinfo``'s model name), with
    whether it does bf16 in hardware: what a run's wall time and precision depend on."""
    import platform

    import torch

    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as info:
            names = [line.split(":", 1)[1].strip() for line in info if line[:10] == "model name"]
        model = names[0] if names else model
    except OSError:
        pass
    bf16 = "yes" if native_bf16(torch.device("cpu")) else "no"
    return f"{model} (bf16 in hardware: {bf16})"


def resolve_precision(name: str, device) -> str:
    """The precision a run computes in: ``auto`` is bf16 where ``device`` has it in hardware
    (``native_bf16``), else fp32; ``fp32`` and ``bf16`` are taken as asked."""
    if name == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    return name


class Progress:
    """Episodes, smoothed reward and steps/s: a live bar on a terminal, else a line every 30 s."""

    def __init__(self, total: int, label: str, enabled: bool = True):
        self.enabled, self.total, self.label = enabled, total, label
        self.bar = None
        self._last = 0.0
        if enabled and sys.stderr.isatty():
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as RichProgress

            self.bar = RichProgress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[info]}"),
                TimeElapsedColumn(),
                transient=False,
            )
            self.task = self.bar.add_task(label, total=total or None, info="")
            self.bar.start()

    def update(
        self, episodes: int, smooth: float, steps: int, sps: float, evaluated: float | None = None
    ) -> None:
        if not self.enabled:
            return
        info = f"reward(ewma) {smooth:+6.2f}  steps {steps:,}  {sps:,.0f} steps/s"
        if evaluated is not None:
            info += f"  eval {evaluated:+.1f}"
        if self.bar is not None:
            self.bar.update(self.task, completed=episodes, info=info)
        elif time.monotonic() - self._last > 30:
            self._last = time.monotonic()
            tot = f"/{self.total}" if self.total else ""
            print(f"{self.label}: episode {episodes}{tot}  {info}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
