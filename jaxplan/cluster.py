"""Sweeps on a Dask cluster: the cases go to workers, the driver alone writes the table.

`ClusterBackend(backend, cluster)` has the backend interface of `sweeps` (name, options(), run), so a
sweep on a cluster has the spec, the columns and the resume semantics of the same sweep run serially
(it can be started on one and resumed on the other). Each unit of work (one case, or one chunk of
cases for a backend with a `chunk` option, the batched JAX backend) is a Dask task that builds the
backend on its worker once (kept for the worker's later tasks, so its compiled programs stay warm;
the persistent compilation cache is shared where the filesystem is) and returns the unit's rows. A
worker that dies in the middle of a unit loses nothing: the scheduler runs the unit again elsewhere
(up to `distributed.scheduler.allowed-failures` times), and when it gives up each of the unit's
cases becomes a row with status "error" and the reason; the driver yields each unit's rows once, as
units finish, in any order.
"""

import json
import os
import threading

_BUILT = {}
_BUILT_LOCK = threading.Lock()
"""Backends built on this worker process, by (class, options): a worker warms its compilation once."""


def parse_cluster(cluster) -> tuple:
    """("local", N) for "local" / "local:N" (N worker processes, default the machine's cores), or
    ("address", ADDRESS) for a scheduler's address; a ValueError naming the value otherwise."""
    if not isinstance(cluster, str) or not cluster.strip():
        raise ValueError(f"cluster = {cluster!r}: expected 'local', 'local:N' or a scheduler address "
                         "(e.g. tcp://10.0.0.5:8786), or a distributed.Client")
    text = cluster.strip()
    if text == "local":
        return "local", os.cpu_count() or 1
    if text.startswith("local:"):
        n = text.split(":", 1)[1]
        if not n.isdigit() or int(n) < 1:
            raise ValueError(f"cluster = {cluster!r}: expected local:N with N an integer >= 1 (worker processes)")
        return "local", int(n)
    return "address", text


def connect(cluster):
    """(Client, LocalCluster or None): a Client given as is, a LocalCluster of N single-threaded worker
    processes for "local[:N]", or a Client of the scheduler at an address."""
    from distributed import Client, LocalCluster

    if isinstance(cluster, Client):
        return cluster, None
    kind, value = parse_cluster(cluster)
    if kind == "local":
        local = LocalCluster(n_workers=value, threads_per_worker=1, processes=True, dashboard_address=None)
        return Client(local), local
    return Client(value, timeout="30s"), None


def _backend_on_worker(spec):
    """The backend of a spec on this worker: (class, options) builds it once per process as
    class(**options); any other spec is a backend object, used as sent."""
    if not isinstance(spec, tuple):
        return spec
    cls, options = spec
    key = (cls, json.dumps(options, sort_keys=True))
    with _BUILT_LOCK:
        if key not in _BUILT:
            _BUILT[key] = cls(**options)
        return _BUILT[key]


def run_unit(spec, target, unit, scope):
    """A worker's task: the rows [(index, row), ...] of a unit of cases."""
    return list(_backend_on_worker(spec).run(target, unit, scope))


class ClusterBackend:
    """A sweep backend whose cases run on a Dask cluster (see the module docstring). `cluster`:
    "local", "local:N", a scheduler address, or a distributed.Client. `rebuild`: the backend is
    rebuilt on each worker as type(backend)(**backend.options()) (and kept there); else the object
    itself is sent with each task."""

    def __init__(self, backend, cluster, rebuild: bool = False):
        self.inner, self.rebuild = backend, rebuild
        self.cluster = cluster
        self.name = backend.name
        if not isinstance(cluster, str):
            from distributed import Client

            if not isinstance(cluster, Client):
                raise ValueError(f"cluster = {cluster!r}: expected 'local', 'local:N', a scheduler address or a "
                                 "distributed.Client")
        else:
            parse_cluster(cluster)

    def options(self) -> dict:
        return self.inner.options()

    def _spec(self):
        return (type(self.inner), self.inner.options()) if self.rebuild else self.inner

    def run(self, target, cases, scope: str = "plan"):
        """Yield (index, row) for each (index, case), unit by unit as the workers finish them."""
        from distributed import as_completed

        cases = list(cases)
        if not cases:
            return
        size = int(self.inner.options().get("chunk", 1))
        units = [cases[a:a + size] for a in range(0, len(cases), size)]
        client, local = connect(self.cluster)
        try:
            spec = self._spec()  # sent with each task (scattered data would die with its workers)
            futures = {client.submit(run_unit, spec, target, unit, scope, pure=False): unit for unit in units}
            for fut in as_completed(futures):
                unit = futures.pop(fut)
                try:
                    rows = fut.result()
                except Exception as err:  # the scheduler gave up (e.g. the unit's workers kept dying)
                    rows = [(index, {"status": "error", "error": f"{type(err).__name__}: {err}"}) for index, _ in unit]
                yield from rows
        finally:
            for fut in futures:
                fut.cancel()
            if local is not None:
                client.close()
                local.close()
            elif not _is_client(self.cluster):
                client.close()


def _is_client(obj) -> bool:
    from distributed import Client

    return isinstance(obj, Client)
