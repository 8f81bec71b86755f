"""Where a sweep's trials execute: in this process, on a pool of worker processes, or on Ray.

Each runner's ``run(specs)`` yields ``(spec, ok, record or error text)`` once per trial, in the
order trials finish; ``close()`` releases the workers. ``execute_fn(spec_dict, config_dict)``
runs one trial (`npdpw.experiment.execute`; tests pass scripted ones, importable by name for the
pool, as pickle sends functions by reference).

The pool (`PoolRunner`) gives every worker process its own duplex pipe: the parent sends a
trial, the worker runs it and sends the result back on the same pipe from its main thread.
Nothing is shared between workers, so a worker that dies at any point (raises, exits, is killed
with SIGKILL before, during or after sending its result) can only lose its own trial, and the
parent finds out from the pipe (end of file) or the process sentinel, never by waiting. The
earlier design shared one `multiprocessing.Queue` for all results: its writes go through a
feeder thread that holds a lock shared by every worker, and a worker that died while its feeder
held that lock (or was halfway through writing a message) left the queue unusable for all of
them, so the parent waited forever for a result that no worker could send (issue 9).
"""

from __future__ import annotations

import os
import time
import traceback
from typing import Any, Callable, Iterator


def error_text(e: BaseException) -> str:
    """One trial's error for its failed record: type, message and the last frames (<= 4000 chars)."""
    tb = traceback.format_exception(type(e), e, e.__traceback__)
    return f"{type(e).__name__}: {e} | {''.join(tb[-3:]).strip()}"[:4000]


class InProcessRunner:
    """Trials one after another in this process."""

    def __init__(self, config: dict[str, Any], execute_fn: Callable):
        self.config, self.execute_fn = config, execute_fn

    def run(self, specs) -> Iterator[tuple[Any, bool, Any]]:
        for s in specs:
            try:
                yield s, True, self.execute_fn(s.to_dict(), self.config)
            except Exception as e:  # noqa: BLE001 - a crashed trial is recorded, never dropped
                yield s, False, error_text(e)

    def close(self):
        pass


class LockstepRunner:
    """Trials in this process, ``width`` at a time in lockstep: ``execute_fn(spec_dicts, config)``
    (`npdpw.experiment.execute_lockstep` with its width bound) yields ``(index, ok, payload)``."""

    def __init__(self, config: dict[str, Any], execute_fn: Callable):
        self.config, self.execute_fn = config, execute_fn

    def run(self, specs) -> Iterator[tuple[Any, bool, Any]]:
        specs = list(specs)
        done = set()
        try:
            for i, ok, payload in self.execute_fn([s.to_dict() for s in specs], self.config):
                done.add(i)
                yield specs[i], ok, payload
        except Exception as e:  # noqa: BLE001 - the group itself failed: its unfinished trials did
            for i, s in enumerate(specs):
                if i not in done:
                    yield s, False, error_text(e)

    def close(self):
        pass


LOCKSTEP_CHUNK = 4  # a pool worker in lockstep is sent this many groups' worth of trials at once


def core_shares(workers: int, cores: list[int] | None = None) -> list[list[int]]:
    """Split the usable cores into ``workers`` disjoint shares (round-robin when there are more
    workers than cores: then shares repeat)."""
    cores = sorted(cores if cores is not None else os.sched_getaffinity(0))
    if workers <= len(cores):
        per = len(cores) // workers
        return [cores[i * per:(i + 1) * per] for i in range(workers)]
    return [[cores[i % len(cores)]] for i in range(workers)]


def worker_env(cores: list[int]) -> dict[str, str]:
    """Environment of a worker on ``cores``, set before it imports jax.

    The cores themselves are enforced by `os.sched_setaffinity` at the worker's start, before XLA
    creates its thread pools, which it sizes to the affinity (measured: 13 threads on one core,
    17 on two, all confined to the share). XLA_FLAGS is the parent's plus $NPDPW_WORKER_XLA_FLAGS;
    no thread flag is added by default because any XLA flag changes JAX's persistent-cache key:
    with --xla_cpu_multi_thread_eigen=false a worker recompiled everything the in-process runs had
    cached (first MJX push 132 s instead of about 15 s) while its thread count stayed the same.
    """
    n = str(len(cores))
    flags = " ".join(f for f in (os.environ.get("XLA_FLAGS", ""), os.environ.get("NPDPW_WORKER_XLA_FLAGS", "")) if f)
    return {"OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n, "XLA_FLAGS": flags,
            "NPDPW_WORKER_CORES": ",".join(map(str, cores))}


def _worker_main(cores: list[int], conn) -> None:
    """A pool worker: pin to ``cores``, then run the trials sent on ``conn`` until None or EOF.

    Each result is sent synchronously from this thread (no feeder thread, no shared lock): when
    ``send`` returns, the whole message is in the pipe.
    """
    os.sched_setaffinity(0, cores)  # before jax initialises its thread pools (they size to this)
    while True:
        try:
            item = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if item is None:
            return
        task_id, spec, config, fn = item  # unpickling fn may import modules: not the trial's time
        if isinstance(spec, list):  # a lockstep chunk: fn(specs, config) yields (index, ok, payload)
            try:
                conn.send(("start", task_id))
                for i, ok, payload in fn(spec, config):
                    conn.send(("trial", task_id, i, ok, payload))
                out = ("done", task_id, True, None)
            except (EOFError, OSError):
                return
            except Exception as e:  # noqa: BLE001 - the group failed: its unfinished trials did
                out = ("done", task_id, False, error_text(e))
            try:
                conn.send(out)
            except (EOFError, OSError):
                return
            continue
        try:
            conn.send(("start", task_id))  # the trial's clock (``trial_timeout``) starts now
            out = ("done", task_id, True, fn(spec, config))
        except (EOFError, OSError):
            return
        except Exception as e:  # noqa: BLE001
            out = ("done", task_id, False, error_text(e))
        try:
            conn.send(out)  # pickles first: a result that cannot be pickled raises here, unsent
        except (EOFError, OSError):
            return
        except Exception as e:  # noqa: BLE001
            conn.send(("done", task_id, False, f"the trial's result could not be sent: {error_text(e)}"))


def _pick(pending: list, seen: list[set], i: int) -> int:
    """Index of the next trial for worker ``i``: one of a (table, planner) it has compiled, else
    one no other worker has, else the first (so workers split the compilation between them)."""
    mine = [k for k, s in enumerate(pending) if (s.table, s.planner) in seen[i]]
    if mine:
        return mine[0]
    others = set().union(*(seen[w] for w in range(len(seen)) if w != i))
    return next((k for k, s in enumerate(pending) if (s.table, s.planner) not in others), 0)


def block_of(spec) -> tuple:
    """The block a trial plans on and the time it is given: (table, budget, trial index)."""
    return (spec.table, float(spec.budget), int(spec.trial))


def _pick_block(pending: list, current: tuple | None, started: set) -> int:
    """Index of the next trial for a worker on block ``current``: the next of that block's planners,
    else the first trial of a block no worker has started, else the first (with no block left to
    start, an idle worker helps with the planners left of a block another worker is on: they run
    at the same moment)."""
    if current is not None:
        k = next((k for k, s in enumerate(pending) if block_of(s) == current), None)
        if k is not None:
            return k
    return next((k for k, s in enumerate(pending) if block_of(s) not in started), 0)


def block_order(specs: list, planners: list[str] | tuple[str, ...]) -> list:
    """``specs`` block by block (table, budget, trial), the planners of block i in ``planners``
    order rotated by i: so at time budgets each block's planners run back to back on one worker,
    under the same load, and no planner is always first or last of its block."""
    rank = {p: j for j, p in enumerate(planners)}
    n = max(1, len(planners))
    return sorted(specs, key=lambda s: (*block_of(s), (rank.get(s.planner, n) - int(s.trial)) % n))


STARTUP_GRACE_S = 120.0  # the longest a worker may take to start a trial it was sent


class _Worker:
    """One pool worker: its process, the parent's end of its pipe, and its trial in flight."""

    __slots__ = ("proc", "conn", "task", "seen", "block")

    def __init__(self, proc, conn, block=None):
        self.proc, self.conn = proc, conn
        self.task: list | None = None  # [task id, spec, deadline of the trial timeout]
        self.seen: set = set()  # (table, planner) pairs it has compiled
        self.block = block  # the block (`block_of`) of its last trial, with ``keep_blocks``

    def stop(self, grace_s: float) -> None:
        """Give the process ``grace_s`` seconds to exit, then kill it; close the pipe."""
        if grace_s > 0:
            self.proc.join(timeout=grace_s)
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=5)
        try:
            self.conn.close()
        except OSError:
            pass


class PoolRunner:
    """``workers`` spawned processes, each pinned to its share of the cores (`core_shares`).

    Each worker keeps its own models, agents and compiled code, and is handed trials one at a
    time over its own pipe, preferring trials of a (table, planner) it has already compiled.
    Whatever a worker does, every trial is yielded exactly once:
      * the trial raises: its error is sent back (ok False);
      * the worker dies (exit, segfault, SIGKILL, out of memory) at any point: its trial in
        flight fails with ``WorkerDied`` (unless its whole result had arrived first), and a new
        worker with a new pipe replaces it; an idle worker that dies is replaced too;
      * the trial runs longer than ``trial_timeout`` seconds (None: no limit): the worker is
        killed and replaced, and the trial fails with ``TrialTimeout``. Count the first trial's
        compilation (tens of seconds per planner) in the limit.
    ``keep_blocks`` (for time budgets): a worker runs every planner of a block (`block_of`) back
    to back before it starts another block, taking blocks in the order given (`block_order`), so
    the planners of one block share one core at one moment and whatever else loads the machine
    falls on all of them alike; otherwise trials go by what a worker has compiled (`_pick`).
    ``poll_s`` bounds how long the parent sleeps between checks.
    ``lockstep`` N > 0: a worker is sent ``LOCKSTEP_CHUNK`` x N trials at once (of one (table,
    planner) where it can) and ``execute_fn(spec_dicts, config)`` runs them N at a time in
    lockstep, sending each record as its trial finishes; a worker that dies fails the chunk's
    unfinished trials, and ``trial_timeout`` then bounds the time between two of its records.
    """

    def __init__(self, config: dict[str, Any], workers: int, execute_fn: Callable,
                 trial_timeout: float | None = None, poll_s: float = 0.5, keep_blocks: bool = False,
                 lockstep: int = 0):
        import multiprocessing as mp

        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if trial_timeout is not None and not trial_timeout > 0:
            raise ValueError(f"trial_timeout must be > 0 seconds, got {trial_timeout!r}")
        self.config, self.execute_fn = config, execute_fn
        self.trial_timeout, self.poll_s, self.keep_blocks = trial_timeout, poll_s, keep_blocks
        if lockstep and keep_blocks:
            raise ValueError("lockstep needs simulation budgets: it cannot keep time-budget blocks together")
        self.chunk = LOCKSTEP_CHUNK * lockstep if lockstep > 0 else 0
        self.ctx = mp.get_context("spawn")  # never fork a process that has started XLA
        self.shares = core_shares(workers)
        self.workers: list[_Worker | None] = [None] * workers
        self.restarts = 0  # workers replaced after dying or timing out
        for i in range(workers):
            self._start(i)

    @property
    def procs(self) -> list:
        return [w.proc for w in self.workers]

    def _start(self, i: int) -> None:
        parent_end, child_end = self.ctx.Pipe(duplex=True)
        env = worker_env(self.shares[i])
        saved = {k: os.environ.get(k) for k in env}
        os.environ.update(env)  # spawned children copy the environment at start
        try:
            p = self.ctx.Process(target=_worker_main, args=(self.shares[i], child_end), daemon=True)
            p.start()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        child_end.close()  # only the child holds it now: its death is EOF on parent_end
        old = self.workers[i]
        self.workers[i] = _Worker(p, parent_end, None if old is None else old.block)  # a block outlives its worker

    def _replace(self, i: int) -> None:
        """Kill worker i (if still running), drop its pipe and start a fresh one."""
        self.workers[i].stop(0.0)
        self.restarts += 1
        self._start(i)

    def _receive(self, i: int):
        """The message on worker i's pipe, or None when the pipe is broken (the worker died)."""
        try:
            return self.workers[i].conn.recv()
        except Exception:  # noqa: BLE001 - EOF, a torn message, anything: the worker is lost
            return None

    def run(self, specs) -> Iterator[tuple[Any, bool, Any]]:
        from multiprocessing.connection import wait

        pending = list(specs)
        next_id = 0
        started: set = set()  # blocks a worker has begun (``keep_blocks``)
        while pending or any(w.task is not None for w in self.workers):
            for i, w in enumerate(self.workers):  # hand a trial to every idle worker
                if w.task is not None or not pending:
                    continue
                if self.keep_blocks:
                    s = pending.pop(_pick_block(pending, w.block, started))
                    w.block = block_of(s)
                    started.add(w.block)
                else:
                    s = pending.pop(_pick(pending, [x.seen for x in self.workers], i))
                w.seen.add((s.table, s.planner))
                if self.chunk:  # a lockstep chunk: more of the same (table, planner), then any
                    s = [s]
                    while pending and len(s) < self.chunk:
                        k = next((k for k, x in enumerate(pending) if (x.table, x.planner) == (s[0].table, s[0].planner)), 0)
                        s.append(pending.pop(k))
                # until the worker says it started the trial (a new worker first starts Python and
                # imports), the limit is generous; from then on it is ``trial_timeout``
                w.task = [next_id, s, time.monotonic() + max(self.trial_timeout or 0.0, STARTUP_GRACE_S), set()]
                next_id += 1
                payload = [x.to_dict() for x in s] if self.chunk else s.to_dict()
                try:
                    w.conn.send((w.task[0], payload, self.config, self.execute_fn))
                except Exception:  # noqa: BLE001 - a dead worker: found below, its trial failed
                    pass
            timeout = self.poll_s
            if self.trial_timeout is not None:
                now = time.monotonic()
                ends = [w.task[2] - now for w in self.workers if w.task is not None]
                timeout = max(0.0, min([timeout, *ends]))
            by_handle = {}
            for i, w in enumerate(self.workers):
                by_handle[w.conn] = i
                by_handle[w.proc.sentinel] = i
            ready = {by_handle[h] for h in wait(list(by_handle), timeout)}
            for i in sorted(ready):
                w = self.workers[i]
                lost = False  # its pipe is broken: EOF or a torn message
                while w.conn.poll(0):  # messages first, even from a worker that died after sending
                    msg = self._receive(i)
                    if msg is None:
                        lost = True
                        break
                    if w.task is None or msg[1] != w.task[0]:
                        continue  # not the trial in flight (cannot happen with one pipe a worker)
                    elif msg[0] == "start":
                        if self.trial_timeout is not None:
                            w.task[2] = time.monotonic() + self.trial_timeout
                    elif msg[0] == "trial":  # one record of a lockstep chunk
                        w.task[3].add(msg[2])
                        if self.trial_timeout is not None:
                            w.task[2] = time.monotonic() + self.trial_timeout
                        yield w.task[1][msg[2]], bool(msg[3]), msg[4]
                    else:
                        s, finished = w.task[1], w.task[3]
                        w.task = None
                        if not self.chunk:
                            yield s, bool(msg[2]), msg[3]
                        else:  # the chunk ended; a group that failed failed its unfinished trials
                            for k in range(len(s)):
                                if k not in finished:
                                    yield s[k], False, msg[3] or "the lockstep group ended without this trial's record"
                if lost or not w.proc.is_alive():
                    code = w.proc.exitcode
                    if w.task is not None:
                        lost_specs = self._unfinished(w.task)
                        w.task = None
                        self._replace(i)
                        how = f"exited with code {code}" if code is not None else "sent an unreadable message"
                        for s in lost_specs:
                            yield s, False, f"WorkerDied: worker {i} {how} during the trial (replaced)"
                    else:
                        self._replace(i)
            if self.trial_timeout is not None:
                now = time.monotonic()
                for i, w in enumerate(self.workers):
                    if w.task is not None and now >= w.task[2]:
                        lost_specs = self._unfinished(w.task)
                        w.task = None
                        self._replace(i)
                        for s in lost_specs:
                            yield s, False, (f"TrialTimeout: the trial ran over {self.trial_timeout:g} s; "
                                             f"worker {i} was killed and replaced")

    def _unfinished(self, task: list) -> list:
        """The trials of a worker's task in flight that have no record yet."""
        if not self.chunk:
            return [task[1]]
        return [s for k, s in enumerate(task[1]) if k not in task[3]]

    def close(self):
        for w in self.workers:
            if w is None:
                continue
            try:
                w.conn.send(None)
            except Exception:  # noqa: BLE001
                pass
        for w in self.workers:
            if w is not None:
                w.stop(10.0)


def _ray_execute(execute_fn, spec, config):
    if isinstance(spec, list):  # a lockstep group: a list of (index, ok, payload)
        try:
            return True, list(execute_fn(spec, config))
        except Exception as e:  # noqa: BLE001
            return False, error_text(e)
    try:
        return True, execute_fn(spec, config)
    except Exception as e:  # noqa: BLE001
        return False, error_text(e)


class RayRunner:
    """Trials as Ray tasks (``address``: a cluster address, or "auto": the running cluster, else a
    new local one). Each task asks for ``cpus_per_trial`` CPUs; a Ray worker process keeps its
    models and compiled agents across the tasks it runs. Needs the ``ray`` extra. ``lockstep`` N > 0:
    a task is a lockstep group of N trials (``execute_fn(spec_dicts, config)``, as `PoolRunner`)."""

    def __init__(self, config: dict[str, Any], address: str, execute_fn: Callable, cpus_per_trial: int = 1,
                 lockstep: int = 0):
        try:
            import ray
        except ImportError:
            raise ValueError("--ray needs Ray: pip install -e '.[ray]'") from None
        self.ray = ray
        self.config, self.execute_fn, self.lockstep = config, execute_fn, lockstep
        env = {"env_vars": {k: v for k, v in worker_env(list(range(cpus_per_trial))).items()
                            if v and k != "NPDPW_WORKER_CORES"}}
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env["env_vars"]["PYTHONPATH"] = os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))
        self._owns = not ray.is_initialized()
        if self._owns:
            kwargs = dict(runtime_env=env, log_to_driver=False, include_dashboard=False)
            try:
                if address == "auto":
                    try:
                        ray.init(address="auto", **kwargs)
                    except (ConnectionError, RuntimeError):
                        ray.init(**kwargs)  # no cluster running: a local one
                else:
                    ray.init(address=address, **kwargs)
            except Exception as e:  # noqa: BLE001 - Ray raises several types for a bad address
                raise ValueError(f"cannot start or reach Ray at {address!r}: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
        self.remote = ray.remote(num_cpus=cpus_per_trial, max_retries=0)(_ray_execute)

    def run(self, specs) -> Iterator[tuple[Any, bool, Any]]:
        ray = self.ray
        specs = list(specs)
        if self.lockstep:
            groups = [specs[k:k + self.lockstep] for k in range(0, len(specs), self.lockstep)]
            refs = {self.remote.remote(self.execute_fn, [s.to_dict() for s in g], self.config): g for g in groups}
        else:
            refs = {self.remote.remote(self.execute_fn, s.to_dict(), self.config): s for s in specs}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                s = refs.pop(ref)
                try:
                    ok, payload = ray.get(ref)
                except Exception as e:  # noqa: BLE001 - the worker died or Ray failed the task
                    ok, payload = False, error_text(e)
                if not self.lockstep:
                    yield s, ok, payload
                    continue
                got = {i: (o, p) for i, o, p in payload} if ok else {}
                for k, spec in enumerate(s):
                    yield (spec, *got[k]) if k in got else (spec, False, payload if not ok else "no record")

    def close(self):
        if self._owns:
            self.ray.shutdown()
