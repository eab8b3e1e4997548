"""Parallel, resumable runs of independent segments on dask.distributed (CONVENTIONS, "Parallel runs").

A long chain of overlapping intervals is cut into *segments* of a fixed number of intervals
(:func:`segment_ranges`), each started afresh (the global first stage) and fitted as one task, the
chain within it as before; the segmentation depends only on the flight and the settings, never on
the number of workers, so that 1, 2 or 20 workers — or none — give the same product.

:func:`client` connects to the cluster at ``DASK_SCHEDULER_ADDRESS`` (or an explicit address: a
notebook parameter) within a timeout, or starts a :class:`distributed.LocalCluster` sized to the
machine: one process per core, one thread each (the estimators' BLAS and numba kernels are
single-threaded; threads would only contend for the GIL). :func:`run_segments` runs the tasks —
in this process without a client —, keeps each finished result in ``<out_dir>/.partial/<method>/``
(:class:`PartialStore`) under a key that digests everything the result depends on
(:func:`digest`), reuses what it finds there, and reports progress; dask retries a task whose
worker was lost.

``python -m recon.estimation.parallel serve`` starts one local cluster for several runs (``make
flights``), prints its address, writes it to ``--address-file`` and stays up until it is
terminated or its parent process ends.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from pathlib import Path

import numpy as np

__all__ = ["ADDRESS_VARIABLE", "CONNECT_TIMEOUT_S", "CACHE_VERSION", "PARTIAL_DIR", "LOCAL_CLUSTER_CONFIG", "client", "preload",
           "default_workers", "segment_ranges", "digest", "code_digest", "dataset_digest", "PartialStore", "run_segments",
           "serve"]

#: The environment variable naming an existing scheduler (``tcp://host:port``).
ADDRESS_VARIABLE = "DASK_SCHEDULER_ADDRESS"
#: Seconds to wait for a scheduler before :func:`client` gives up (an unreachable address is an error, not a hang).
CONNECT_TIMEOUT_S = 20.0
#: Format of the partial results; bumped when their content changes meaning.
CACHE_VERSION = 1
#: Folder of the partial results inside an output directory.
PARTIAL_DIR = ".partial"
#: dask settings of the local clusters started here. dask's nanny gives its workers
#: ``MALLOC_TRIM_THRESHOLD_=65536``; setting it also switches off glibc's dynamic mmap threshold,
#: so that every numpy temporary above 128 KiB (the fits' Jacobians) is mapped and unmapped
#: afresh: the whole-flight batch LSQ took 20 % longer on a worker than in one process (9 s of
#: page faults, measured). The workers keep glibc's defaults, as the process that starts them.
LOCAL_CLUSTER_CONFIG = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}


def _reduce_tle_orbit(orbit):
    """Pickle a :class:`recon.orbit.TLEOrbit` by its lines (sgp4's ``Satrec`` cannot be pickled;
    it is rebuilt from them, exactly)."""
    return type(orbit), (orbit.line1, orbit.line2, orbit.epoch, orbit.max_age_days)


def _register_reducers():
    import copyreg

    from ..orbit import TLEOrbit

    # the environment factory a task carries holds the orbit, and a TLE orbit holds a Satrec
    copyreg.pickle(TLEOrbit, _reduce_tle_orbit)


_register_reducers()


def default_workers() -> int:
    """Worker processes of a local cluster: the cores this process may run on."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):  # not Linux
        return max(os.cpu_count() or 1, 1)


def client(address=None, *, n_workers=None, timeout_s=CONNECT_TIMEOUT_S):
    """A :class:`distributed.Client`: of the cluster at ``address``, else at ``DASK_SCHEDULER_ADDRESS``,
    else of a new local cluster.

    Parameters
    ----------
    address : str, optional
        Scheduler address (``tcp://host:port``); None: the environment variable, then a local cluster.
    n_workers : int, optional
        Processes of the local cluster (one thread each); :func:`default_workers` when None.
        Ignored when connecting to an existing cluster.
    timeout_s : float
        Seconds to wait for an existing scheduler.

    Returns
    -------
    distributed.Client
        ``close()`` it when done: that also shuts a local cluster down (an existing one stays up).

    Raises
    ------
    ConnectionError
        When no scheduler answers at the address within ``timeout_s`` (or the address is malformed).
    """
    from distributed import Client

    source = "given"
    if not address:
        address, source = os.environ.get(ADDRESS_VARIABLE) or None, ADDRESS_VARIABLE
    if address:
        try:
            c = Client(address, timeout=f"{float(timeout_s)}s")
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise ConnectionError(f"no dask scheduler answered at {address!r} ({source}) within {timeout_s:g} s: "
                                  f"{type(exc).__name__}: {exc}") from exc
    else:
        import dask

        # processes, not threads: the fits hold the GIL between their compiled kernels. dask's own
        # ``scheduler-address`` setting (which it may have read from the environment) is ignored here:
        # this branch is the local cluster, and the client owns it (closing it closes the cluster)
        with dask.config.set({"scheduler-address": None, **LOCAL_CLUSTER_CONFIG}):
            c = Client(n_workers=int(n_workers or default_workers()), threads_per_worker=1, processes=True,
                       dashboard_address=None)
    preload(c)
    return c


def _preload_worker():
    """Import the estimators and read the space-weather table (≈ 5 s of a fresh process)."""
    from .. import spaceweather
    from . import lsq_dynamic  # noqa: F401

    spaceweather._daily()
    return os.getpid()


def preload(client):
    """Have every worker import the estimators and load its tables now, in the background: a fresh
    worker spends ≈ 5 s on them, which then overlaps with the caller's own set-up (reading and
    preparing the telemetry) instead of delaying its first task. Returns the futures (to wait for
    them, e.g. before timing); they run to the end whether kept or not."""
    from distributed import fire_and_forget

    futures = [client.submit(_preload_worker, workers=[worker], allow_other_workers=False, pure=False,
                             key=f"recon-preload-{worker}-{os.getpid()}-{id(client)}")
               for worker in client.scheduler_info().get("workers", {})]
    fire_and_forget(futures)
    return futures


def segment_ranges(n_items, segment_length):
    """Cut ``n_items`` consecutive items into ⌈n / ``segment_length``⌉ runs of as equal a length as
    possible (at most ``segment_length``; the longer ones first). Returns [(first, end), …], end
    exclusive. Depends on nothing else: the same flight and settings give the same segments on any
    cluster."""
    n, length = int(n_items), int(segment_length)
    if length < 1:
        raise ValueError(f"segment length must be ≥ 1 item, got {segment_length}")
    if n <= 0:
        return []
    k = -(-n // length)
    sizes = [n // k + (1 if i < n % k else 0) for i in range(k)]
    ends = np.cumsum(sizes)
    return [(int(e - s), int(e)) for s, e in zip(sizes, ends, strict=True)]


def _canonical(obj):
    """A JSON-able form of ``obj`` for :func:`digest`: arrays by dtype, shape and a hash of their bytes."""
    if isinstance(obj, np.ndarray):
        data = obj.astype(str) if obj.dtype == object else np.ascontiguousarray(obj)
        return {"dtype": str(data.dtype), "shape": list(data.shape), "sha256": hashlib.sha256(data.tobytes()).hexdigest()}
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return repr(float(obj))  # every bit of a float, not a rounded print
    if isinstance(obj, (np.integer, np.bool_)):
        return obj.item()
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    return str(obj)


def digest(*parts) -> str:
    """SHA-256 (hex) of ``parts`` (nested dicts, lists, numbers, strings, arrays): the key of a partial result."""
    return hashlib.sha256(json.dumps(_canonical(list(parts)), sort_keys=True).encode()).hexdigest()


def dataset_digest(ds) -> str:
    """SHA-256 of an xarray Dataset's variables and coordinates (names, values), not its attributes."""
    return digest({name: np.asarray(var.values) for name, var in ds.variables.items()})


_CODE_DIGEST = None


def code_digest() -> str:
    """SHA-256 of the ``recon`` package's Python sources: a partial result made by other code is not reused."""
    global _CODE_DIGEST
    if _CODE_DIGEST is None:
        root = Path(__file__).resolve().parents[1]
        h = hashlib.sha256()
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
        _CODE_DIGEST = h.hexdigest()
    return _CODE_DIGEST


class PartialStore:
    """Finished segments of a run, one (cloud)pickle per segment in ``<out_dir>/.partial/<method>/<key>.pkl``.

    Written atomically (:func:`recon.io.atomic_path`) as each segment completes, so an interrupted
    run leaves only whole files; a file that cannot be read is ignored (recomputed). The key must
    digest every input of the result (:func:`digest`): a different input never finds it. The
    files are pickles: read only those of an output folder you trust (your own).
    """

    def __init__(self, out_dir, method):
        from ..paths import resolve

        self.folder = resolve(out_dir) / PARTIAL_DIR / method

    def path(self, key) -> Path:
        return self.folder / f"{key}.pkl"

    def load(self, key):
        """The stored result of ``key``, or None."""
        path = self.path(key)
        if not path.exists():
            return None
        try:
            with open(path, "rb") as f:
                stored = pickle.load(f)
        except Exception:  # a damaged or foreign file: recomputed, never trusted
            return None
        if not (isinstance(stored, dict) and stored.get("key") == key and stored.get("version") == CACHE_VERSION):
            return None
        return stored["result"]

    def clear(self) -> int:
        """Remove every stored result (once the product they make is written). Returns how many."""
        files = sorted(self.folder.glob("*.pkl")) if self.folder.exists() else []
        for path in files:
            path.unlink(missing_ok=True)
        for folder in (self.folder, self.folder.parent):  # the method's folder, then .partial, when empty
            try:
                folder.rmdir()
            except OSError:
                break
        return len(files)

    def save(self, key, result) -> Path:
        import cloudpickle  # (a dask dependency) results may hold closures: an orbit's density function

        from ..io import atomic_path

        with atomic_path(self.path(key)) as tmp, open(tmp, "wb") as f:
            cloudpickle.dump({"key": key, "version": CACHE_VERSION, "result": result}, f, protocol=pickle.HIGHEST_PROTOCOL)
        return self.path(key)


def _identity(x):
    return x


def run_segments(func, context, items, keys, *, client=None, store=None, on_done=None, retries=2, name="segment"):
    """Run ``func(context, item)`` for every item — in this process without a ``client``, else as
    dask tasks — reusing and keeping the results in ``store``.

    Parameters
    ----------
    func : callable
        ``func(context, item) -> result``, a module-level (importable) function or a picklable
        callable object.
    context : object
        What every task shares (picklable). On a cluster it is held as one task's result, so a
        worker lost with it costs a recomputation (a copy), not the run.
    items, keys : sequences
        One per task; ``keys[i]`` digests everything ``func(context, items[i])`` depends on.
    store : PartialStore, optional
        Where finished results are kept and looked up.
    on_done : callable, optional
        ``on_done(i, result, reused)`` after each task (in completion order; reused results first).
    retries : int
        Further attempts of a task that raised (a lost worker's tasks are rescheduled by dask anyway).

    Returns
    -------
    list
        The results in the order of ``items``.

    Raises
    ------
    RuntimeError
        When tasks failed after their retries (the others finished and are kept in ``store``).
    """
    results = [None] * len(items)
    todo = []
    for i, key in enumerate(keys):
        found = store.load(key) if store is not None else None
        if found is None:
            todo.append(i)
            continue
        results[i] = found
        if on_done is not None:
            on_done(i, found, True)

    def finish(i, result):
        if store is not None:
            store.save(keys[i], result)
        results[i] = result
        if on_done is not None:
            on_done(i, result, False)

    if client is None:
        for i in todo:
            finish(i, func(context, items[i]))
        return results
    if not todo:
        return results
    from distributed import as_completed

    token = digest(*keys)[:16]  # this run's context, not another's on a shared cluster
    shared = client.submit(_identity, context, key=f"{name}-context-{token}-{os.getpid()}", pure=False)
    futures = {client.submit(func, shared, items[i], key=f"{name}-{i}-{keys[i][:24]}", retries=retries, pure=False): i
               for i in todo}
    errors = []
    try:
        for fut in as_completed(list(futures)):
            i = futures[fut]
            try:
                result = fut.result()
            except Exception as exc:  # the others go on; reported together at the end
                errors.append((i, exc))
                continue
            finally:
                fut.release()
            finish(i, result)
    finally:
        client.cancel([f for f in futures if not f.done()] + [shared])
    if errors:
        i, exc = errors[0]
        raise RuntimeError(f"{len(errors)} of {len(items)} {name} tasks failed after {retries} retries "
                           f"(the finished ones are kept); first, task {i}: {type(exc).__name__}: {exc}") from exc
    return results


def serve(n_workers=None, address_file=None, *, poll_s=1.0):
    """Start a local cluster, print its address (and write it to ``address_file``), and keep it up
    until SIGTERM/SIGINT or until the parent process ends (so that a ``make`` target that started
    it in the background cannot leave it behind)."""
    import signal
    import time

    import dask
    from distributed import LocalCluster

    parent = os.getppid()
    stop = []
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda *_: stop.append(True))
    with dask.config.set(LOCAL_CLUSTER_CONFIG):
        cluster = LocalCluster(n_workers=int(n_workers or default_workers()), threads_per_worker=1, processes=True,
                               dashboard_address=None)
    address = cluster.scheduler_address
    path = Path(address_file) if address_file else None
    try:
        if path is not None:
            from ..io import atomic_path

            with atomic_path(path) as tmp:  # a reader polling for the file sees all of it or nothing
                Path(tmp).write_text(address + "\n")
        print(f"dask scheduler at {address} ({len(cluster.workers)} workers, 1 thread each)", flush=True)
        while not stop and os.getppid() == parent:
            time.sleep(poll_s)
    finally:
        cluster.close()
        if path is not None and path.exists():
            path.unlink()


def main(argv=None):
    import argparse

    ap = argparse.ArgumentParser(prog="python -m recon.estimation.parallel", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    sp = sub.add_parser("serve", help="start a local dask cluster and stay up until terminated or the parent exits")
    sp.add_argument("--workers", type=int, default=None, help="worker processes (default: the cores available)")
    sp.add_argument("--address-file", default=None, help="write the scheduler address to this file (removed at exit)")
    args = ap.parse_args(argv)
    if args.command == "serve":
        serve(args.workers, args.address_file)


if __name__ == "__main__":
    main()
