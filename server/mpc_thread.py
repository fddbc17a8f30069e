"""The MPC's spread re-solves on a worker thread (`controllers.ddp.StageRunner`).

The hierarchical controller starts a re-solve every 10 ms and, with `stages_per_tick` = n,
applies it at the first tick after which n stages per tick would have finished it. Inline, those
stages run inside the control ticks (~20 µs of a ~115 µs Krang tick, amortized). Here the whole
solve runs on a worker thread as soon as it is submitted, on the other core, and `ended_within`
answers what the inline stages would have: the same plan, applied at the same tick, bit for bit
(MJPC's planner runs beside its physics the same way; this one keeps the inline schedule, so
runs stay reproducible). The control loop waits only when the worker has not yet got as far as
the inline stages would have.

The worker lives in one compiled call (`serve_kernel`) that never needs the GIL: a Python
thread handing jobs over through Events paid ~50 µs per hand-over in GIL switches and idle-core
wake-ups, more than the solve it moved (docs/performance.md). The kernel watches a mailbox of
int64s (`POLL_US` between looks for `POLL_WINDOW_NS` after a job, then asleep on a futex that
the next post wakes), solves each posted job in place, bound to its arguments (the job's
workspace, weights and parameter vector: an MPC's re-solves share them, so a post copies
nothing; a job's inputs must not change until it has ended, as its workspace's), and returns
to Python after `IDLE_S` without a job (a paused loop costs no CPU); the next submit wakes the
thread into it again. Linux on x86-64 or arm64 only (the kernel calls libc's usleep,
clock_gettime and the futex syscall); `runner_for_platform` gives the inline runner elsewhere.
A worker that stops fails its job (`StageRunnerError`) and the runner runs the stages inline
from then on.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import platform
import sys
import threading
import time
import weakref

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from controllers import ddp
from controllers.errors import StageRunnerError

POLL_US = 20  # the worker's first sleeps between looks at its mailbox
# after a job the worker looks at its mailbox every POLL_US (then 2×, 4×) for POLL_WINDOW_NS,
# then sleeps on it (a futex) until the next post wakes it: a loop at ≥ 5× real time posts
# within the window and pays nothing for it, a slower one pays the wake-up (~20 µs here)
# where it has time to spare, and no loop keeps the worker's core busy with looks
POLL_WINDOW_NS = 2_000_000
SYS_FUTEX = {"x86_64": 202, "aarch64": 98}.get(platform.machine(), -1)
FUTEX_WAIT_PRIVATE, FUTEX_WAKE_PRIVATE = 128, 129
PR_SET_TIMERSLACK = 29  # prctl option (linux/prctl.h)
IDLE_S = 0.2  # without a job for this long, the worker leaves its kernel (and sleeps)
WAIT_S = 20e-6  # the waits' sleep while the worker is out of its kernel (releases the GIL)
WAIT_LIMIT_S = 0.5  # a worker silent this long is reported (a solve takes ~0.3 ms)
# mailbox slots: jobs posted / solved, a request to leave the kernel, the kernel running,
# the last solve's start and end (CLOCK_MONOTONIC ns), the futex word and the worker sleeping
# on it
POSTED, SOLVED, LEAVE, RUNNING, T_START_NS, T_END_NS, WAKE, SLEEPING = range(8)
# the job's scalars, in the runner's float buffer
(
    S_KIND,
    S_DT,
    S_MAX_ITER,
    S_TOL_REL,
    S_TOL_GRAD,
    S_MU_INIT,
    S_MU_MIN,
    S_MU_MAX,
    S_LINE_SEARCH,
    S_ACCEPT,
) = range(10)


@intrinsic
def _usleep(typingctx, us):
    """libc usleep(us): the worker's idle wait (an opaque call: the mailbox is read again)."""

    def codegen(context, builder, signature, args):
        i32 = ir.IntType(32)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(i32, [i32]), "usleep")
        return builder.call(fn, [builder.trunc(args[0], i32)])

    return types.int32(types.int64), codegen


@intrinsic
def _monotonic_ns(typingctx):
    """clock_gettime(CLOCK_MONOTONIC) in ns (the clock of time.perf_counter on Linux)."""

    def codegen(context, builder, signature, args):
        i32, i64 = ir.IntType(32), ir.IntType(64)
        timespec = ir.LiteralStructType([i64, i64])
        ts = cgutils.alloca_once(builder, timespec)
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(i32, [i32, timespec.as_pointer()]), "clock_gettime"
        )
        builder.call(fn, [ir.Constant(i32, 1), ts])  # CLOCK_MONOTONIC
        sec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 0))
        nsec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 1))
        return builder.add(builder.mul(sec, ir.Constant(i64, 1_000_000_000)), nsec)

    return types.int64(), codegen


@intrinsic
def _futex(typingctx, mail, slot, op, val, timeout_ns):
    """syscall(SYS_futex, &mail[slot] (its low 32 bits), op, val, timeout): the worker sleeps
    on its mailbox (FUTEX_WAIT) until the loop posts a job and wakes it (FUTEX_WAKE)."""

    def codegen(context, builder, signature, args):
        i32, i64 = ir.IntType(32), ir.IntType(64)
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        word = builder.bitcast(builder.gep(ary.data, [args[1]]), i32.as_pointer())
        timespec = ir.LiteralStructType([i64, i64])
        ts = cgutils.alloca_once(builder, timespec)
        billion = ir.Constant(i64, 1_000_000_000)
        builder.store(builder.sdiv(args[4], billion), cgutils.gep_inbounds(builder, ts, 0, 0))
        builder.store(builder.srem(args[4], billion), cgutils.gep_inbounds(builder, ts, 0, 1))
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(i64, [i64], var_arg=True), "syscall"
        )
        null = ir.Constant(i32.as_pointer(), None)
        return builder.call(
            fn, [ir.Constant(i64, SYS_FUTEX), word, args[2], args[3], ts, null, ir.Constant(i64, 0)]
        )

    return types.int64(mail, types.int64, types.int64, types.int64, types.int64), codegen


@intrinsic
def _fence(typingctx):
    """A full memory fence: the plan is in memory before the mailbox says it is solved."""

    def codegen(context, builder, signature, args):
        builder.fence("seq_cst")
        return context.get_dummy_value()

    return types.void(), codegen


@njit(cache=True)
def _nudge(mail, post):
    """Post a job (post = 1) or just make the worker look (0: `LEAVE`): its futex word
    changes, and a worker sleeping on it is woken."""
    mail[POSTED] += post
    mail[WAKE] += 1
    _fence()  # (the worker's SLEEPING is read after the post is visible)
    if mail[SLEEPING]:
        _futex(mail, WAKE, FUTEX_WAKE_PRIVATE, 1, 0)


@functools.cache
def serve_kernel(nx: int, nu: int):
    """The worker's compiled loop for nx states and nu controls (`ddp.solve_stages` inlined,
    as in `ddp.kernels`: the same arithmetic, so the same plan; `ddp.SOURCE_KEY` in the
    closure makes an edit of the inlined code a new build, not a stale cached one)."""
    source_key = ddp.SOURCE_KEY

    @njit(cache=True, nogil=True, error_model="numpy")
    def serve(
        mail,
        scalars,
        p,
        x0,
        U,
        Xref,
        Uref,
        Q,
        R,
        Qf,
        bounds,
        X,
        K,
        kff,
        Xn,
        Un,
        cost_log,
        info,
        poll_us,
        idle_ns,
    ):
        if source_key < 0:  # (never: the key is in the closure for numba's cache)
            return
        last_ns = _monotonic_ns()  # of the last job (or of the entry)
        while mail[LEAVE] == 0:
            word = mail[WAKE]
            _fence()  # (read before the post: a post after it changes the word)
            posted = mail[POSTED]
            if posted == mail[SOLVED]:
                since_ns = _monotonic_ns() - last_ns
                if since_ns > idle_ns:
                    break
                if since_ns < POLL_WINDOW_NS:  # a fast loop posts again within ~1 ms
                    _usleep(poll_us << min(since_ns // (POLL_WINDOW_NS // 3), 2))
                    continue
                mail[SLEEPING] = 1  # the loop's post wakes a sleeping worker
                _fence()
                if mail[POSTED] == mail[SOLVED] and mail[LEAVE] == 0:
                    _futex(mail, WAKE, FUTEX_WAIT_PRIVATE, word, idle_ns - since_ns)
                mail[SLEEPING] = 0
                continue
            mail[T_START_NS] = _monotonic_ns()
            settings = (
                int(scalars[S_MAX_ITER]),
                scalars[S_TOL_REL],
                scalars[S_TOL_GRAD],
                scalars[S_MU_INIT],
                scalars[S_MU_MIN],
                scalars[S_MU_MAX],
                int(scalars[S_LINE_SEARCH]),
                scalars[S_ACCEPT],
            )
            ddp.solve_stages(
                int(scalars[S_KIND]),
                p,
                scalars[S_DT],
                x0,
                U,
                Xref,
                Uref,
                Q,
                R,
                Qf,
                bounds,
                settings,
                (X, K, kff, Xn, Un, cost_log, info),
                ddp.ALL_STAGES,
                nx,
                nu,
            )
            mail[T_END_NS] = _monotonic_ns()
            _fence()
            mail[SOLVED] = posted
            last_ns = mail[T_END_NS]
        mail[RUNNING] = 0

    return serve


class ThreadStages:
    """A `StageRunner` with one worker thread (started at the first submit; it ends when the
    runner is closed or garbage-collected)."""

    def __init__(self, poll_us: int = POLL_US, idle_s: float = IDLE_S) -> None:
        self._mail = np.zeros(8, dtype=np.int64)
        self._wake = threading.Event()
        self._lock = threading.Lock()  # the worker's entry vs new arguments (`_load`)
        self._box: list = [None]  # the kernel's arguments, read by the worker at entry
        self._poll = (max(int(poll_us), 1), int(idle_s * 1e9))
        self._args: tuple | None = None  # the job arguments the worker's kernel is bound to
        self._job: ddp.DdpJob | None = None
        self._posted: ddp.DdpJob | None = None  # the last job posted to the worker
        self._collected = False  # the last job's results taken into it
        self._warm: set = set()  # the (nx, nu) whose kernel is loaded
        self._closed = [False]
        self._thread: threading.Thread | None = None
        # the CPUs the worker may use: the creating thread's, less those of a loop thread
        # pinned to its own core (`wheelie bridge --control-cpus`): the worker would take
        # turns with the loop on its core otherwise (a thread inherits its creator's CPUs)
        self._cpus = _affinity()
        self._errors: list = []  # what stopped the worker thread
        # where the worker could not run (its kernel failed to load, its thread stopped):
        # the stages inline from then on, so the MPC goes on
        self.fallback: ddp.InlineStages | None = None
        weakref.finalize(self, _close, self._closed, self._mail, self._wake)

    # --- StageRunner ---------------------------------------------------------------------
    def warm(self, nx: int, nu: int) -> None:
        """Load the worker's kernel and the post now (numba's cache: ~45 ms, which the
        first spread solve's ticks would otherwise wait for): calls that return at once."""
        if (nx, nu) in self._warm or self.fallback is not None:
            return
        mail = np.zeros(8, dtype=np.int64)
        mail[LEAVE] = 1
        v, m = np.zeros(1), np.zeros((1, 1))
        try:
            serve_kernel(nx, nu)(
                mail,
                np.zeros(10),
                v,
                v,
                m,
                m,
                m,
                m,
                m,
                m,
                m,
                m,
                np.zeros((1, 1, 1)),
                m,
                m,
                m,
                v,
                v,
                *self._poll,
            )
            _nudge(mail, 0)  # (no worker sleeps on this mailbox: only loaded)
        except Exception as exc:  # numba could not build it here: run the stages inline
            self._errors.append(exc)
            self.fallback = ddp.InlineStages()
            return
        self._warm.add((nx, nu))

    def submit(self, job: ddp.DdpJob) -> None:
        """Post `job` to the worker (after the previous one: they may share a workspace)."""
        if self._closed[0]:
            raise RuntimeError("ThreadStages.submit after close")
        self.warm(job.workspace.nx, job.workspace.nu)  # (compiled here, not in the worker)
        if self.fallback is not None:
            self._job = job
            return self.fallback.submit(job)
        mail = self._mail
        if mail[SOLVED] != mail[POSTED]:
            self._wait(lambda mail: mail[SOLVED] == mail[POSTED])
        self._load(job)
        self._job, self._posted, self._collected = job, job, False
        _nudge(mail, 1)
        if self._thread is None:
            others = self._cpus - _affinity()
            self._thread = threading.Thread(
                target=_work,
                args=(
                    self._mail,
                    self._wake,
                    self._lock,
                    self._box,
                    self._closed,
                    self._poll,
                    self._errors,
                    others or self._cpus,
                ),
                name="mpc-stages",
                daemon=True,
            )
            self._thread.start()
        if not mail[RUNNING]:  # (a worker in its kernel sees the post; `_wait` covers one
            self._wake.set()  # that left it just now without seeing it)

    def ended_within(self, job: ddp.DdpJob, max_stages: int) -> bool:
        """True when the solve ends within max_stages stages (it has ended then); waits while
        the worker has run fewer stages than that and not ended."""
        if job is not self._job:
            raise ValueError("ended_within: not the job this runner was given last")
        if self.fallback is not None and job is not self._posted:
            return self.fallback.ended_within(job, max_stages)
        mail = self._mail
        if mail[SOLVED] != mail[POSTED]:
            # the stage count only grows: a stale read waits longer, never answers wrong
            if job.stages > max_stages:
                return False
            self._wait(lambda mail: mail[SOLVED] == mail[POSTED] or job.stages > max_stages)
            if mail[SOLVED] != mail[POSTED]:
                return False
        if not self._collected:  # the worker's time, once
            job.busy_s += 1e-9 * float(mail[T_END_NS] - mail[T_START_NS])
            self._collected = True
        return job.done and job.stages <= max_stages

    def drain(self) -> None:
        """Wait for the job posted last to end (a reset may have abandoned it: its workspace
        is the next job's)."""
        mail = self._mail
        if self.fallback is None and mail[SOLVED] != mail[POSTED]:  # (a stopped worker
            self._wait(lambda mail: mail[SOLVED] == mail[POSTED])  # writes nothing more)

    def close(self) -> None:
        _close(self._closed, self._mail, self._wake)

    # --- internals -----------------------------------------------------------------------
    def _wait(self, ready) -> None:
        """Until ready: look again at once while the worker is in its kernel, sleep (the GIL
        released: the worker needs it to enter its kernel) while it is not. StageRunnerError
        if the worker stopped (the stages run inline from then on: this job is lost, the next
        ones are solved) or has not answered within WAIT_LIMIT_S."""
        deadline, mail = None, self._mail
        while not ready(mail):
            running = mail[RUNNING]
            if self._thread is not None and not running:
                self._wake.set()  # (a worker that left its kernel as a job came: back to it)
            if self._thread is not None and not self._thread.is_alive():
                self.fallback = ddp.InlineStages()
                raise StageRunnerError(
                    "the MPC worker thread stopped; solving inline now",
                    error=repr(self._errors[-1]) if self._errors else None,
                )
            now = time.monotonic()
            if deadline is None:
                deadline = now + WAIT_LIMIT_S
            elif now > deadline:
                raise StageRunnerError("the MPC worker did not answer", waited_s=WAIT_LIMIT_S)
            if not running:  # a worker in its kernel needs no GIL: look again at once (a
                time.sleep(WAIT_S)  # sleep lasts ~70 µs here, the rest of a solve far less)

    def _load(self, job: ddp.DdpJob) -> None:
        """Bind the worker's kernel to the job's own arrays and scalars, unless it is bound to
        them already: an MPC's re-solves share one argument tuple (their inputs are loaded
        into it in place, `Mpc.start_packed`), so a post hands nothing over; a job with other
        arguments takes the worker out of its kernel to rebind it (and back in at the post)."""
        if job.args is self._args:
            return
        (
            kind,
            p,
            dt,
            x0,
            U,
            Xref,
            Uref,
            Q,
            R,
            Qf,
            bounds,
            max_iter,
            tol_rel,
            tol_grad,
            mu_init,
            mu_min,
            mu_max,
            n_line_search,
            accept_ratio,
            X,
            K,
            kff,
            Xn,
            Un,
            cost_log,
            info,
        ) = job.args
        with self._lock:  # no worker enters the kernel with the old arguments meanwhile
            self._mail[LEAVE] = 1
            _nudge(self._mail, 0)
            self._wait(lambda mail: mail[RUNNING] == 0)
            scalars = np.array(
                [
                    kind,
                    dt,
                    max_iter,
                    tol_rel,
                    tol_grad,
                    mu_init,
                    mu_min,
                    mu_max,
                    n_line_search,
                    accept_ratio,
                ],
                dtype=float,
            )
            # (the state bounds are a read-only constant: a writable copy is the type `warm`
            # loaded the kernel for, not a second specialization compiled in the worker)
            self._box[0] = (
                serve_kernel(job.workspace.nx, job.workspace.nu),
                self._mail,
                scalars,
                p,
                x0,
                U,
                Xref,
                Uref,
                Q,
                R,
                Qf,
                np.array(bounds),
                X,
                K,
                kff,
                Xn,
                Un,
                cost_log,
                info,
            )
            self._args = job.args
            self._mail[LEAVE] = 0


def _work(
    mail: np.ndarray,
    wake: threading.Event,
    lock: threading.Lock,
    box: list,
    closed: list,
    poll: tuple[int, int],
    errors: list,
    cpus: set,
) -> None:
    """The worker thread: into the kernel when woken, back to sleep when it idles out (it
    holds no reference to its runner, which may then be collected). An exception ends it
    (kept in `errors`; the runner sees the thread stopped)."""
    _tight_timer_slack()
    if cpus and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, cpus)  # 0: this thread only (Linux)
    while True:
        wake.wait()
        wake.clear()
        with lock:
            if closed[0]:
                return
            mail[RUNNING] = 1  # the kernel clears it when it returns
            serve, *args = box[0]
        try:
            serve(*args, *poll)
        except Exception as exc:
            errors.append(exc)
            mail[RUNNING] = 0
            return


def _affinity() -> set:
    """The calling thread's CPUs (empty where the platform cannot say)."""
    return set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else set()


def _tight_timer_slack() -> None:
    """This thread's sleeps end on time (Linux's default timer slack lets a 20 µs usleep
    last ~70 µs: the worker would notice a job that much later)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).prctl(PR_SET_TIMERSLACK, 1000, 0, 0, 0)  # 1 µs


def _close(closed: list, mail: np.ndarray, wake: threading.Event) -> None:
    closed[0] = True
    mail[LEAVE] = 1
    with contextlib.suppress(Exception):  # (a finalizer may run while the interpreter exits)
        _nudge(mail, 0)
    wake.set()


def runner_for_platform() -> ddp.StageRunner:
    """The worker thread where its kernel runs (Linux on x86-64 or arm64), else the inline
    stages."""
    linux = sys.platform.startswith("linux") and SYS_FUTEX > 0
    return ThreadStages() if linux else ddp.InlineStages()


def give_worker(controller):
    """A controller that spreads its MPC solves (`stage_runner`) gets them run by
    `runner_for_platform()`; the controller, for chaining. (The product's factories: the app's
    and runner's `server.loop.make_controller`, the bridge's `load_controller`.)"""
    if hasattr(controller, "stage_runner"):
        controller.stage_runner = runner_for_platform()
    return controller
