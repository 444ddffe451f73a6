"""Slabs of a reconstruction as Dask tasks (``cbctcal reconstruct --scheduler``).

``local:N`` starts a :class:`dask.distributed.LocalCluster` of N single-threaded worker processes
(numba then runs cores / N threads in each); ``tcp://HOST:PORT`` connects to a running scheduler
(its workers keep their own numba threads). Dask is an optional extra (``pip install cbctcal[dask]``)
imported only here, only when a scheduler is asked for. A worker lost mid-run is Dask's to handle:
the scheduler reruns its tasks elsewhere (up to ``distributed.scheduler.allowed-failures`` times),
and since a slab is a pure function of the filtered projections the output is the same.
"""

from __future__ import annotations

import os
import re
from typing import Callable

from .errors import CbctcalError


class SchedulerError(CbctcalError):
    """A --scheduler that cannot be used: dask missing, a malformed address, an unreachable scheduler."""


def parse_scheduler(spec: str) -> tuple[str, int | str]:
    """``local:N`` -> ("local", N); ``tcp://HOST:PORT`` -> ("tcp", the address).

    Parameters
    ----------
    spec : str
        The ``--scheduler`` value (surrounding blanks ignored).

    Returns
    -------
    kind : str
        ``"local"`` or ``"tcp"``.
    arg : int or str
        The number of local workers (1 to 1024), or the scheduler's address.

    Raises
    ------
    SchedulerError
        Another form, or a number of local workers outside 1 to 1024.
    """
    m = re.fullmatch(r"local:(\d{1,4})", spec.strip())
    if m:
        n = int(m.group(1))
        if not 1 <= n <= 1024:
            raise SchedulerError(f"--scheduler {spec}: between 1 and 1024 local workers")
        return "local", n
    if re.fullmatch(r"tcp://[^\s:/]+:\d{1,5}", spec.strip()):
        return "tcp", spec.strip()
    raise SchedulerError(f"--scheduler {spec!r}: expected local:N (N workers on this machine) or tcp://HOST:PORT "
                         "(a running Dask scheduler)")


def _import_distributed():
    try:
        import distributed
    except ImportError:
        raise SchedulerError("--scheduler needs dask.distributed, which is not installed: "
                             "pip install 'cbctcal[dask]'") from None
    return distributed


class DaskSlabs:
    """A Dask client (and the local cluster it started, if any) to map slab tasks over."""

    def __init__(self, spec: str):
        kind, arg = parse_scheduler(spec)
        distributed = _import_distributed()
        self.cluster = None
        self.threads: int | None = None
        try:
            if kind == "local":
                self.cluster = distributed.LocalCluster(n_workers=arg, threads_per_worker=1, processes=True,
                                                        dashboard_address=None)
                self.threads = max(1, (os.cpu_count() or 1) // arg)
                self.client = distributed.Client(self.cluster)
            else:
                self.client = distributed.Client(arg, timeout="10s")
        except OSError as e:  # a scheduler that does not answer
            self.close()
            raise SchedulerError(f"--scheduler {spec}: cannot reach the Dask scheduler ({e})") from None

    def map(self, fn: Callable, args_list: list[tuple], on_result: Callable) -> None:
        """Submit ``fn(*args)`` for each args; ``on_result(*result)`` in the order they finish.

        Parameters
        ----------
        fn : callable
            The task (picklable: it runs in the workers); it returns a tuple.
        args_list : list of tuple
            One task's arguments each.
        on_result : callable
            Called here with each task's result unpacked, as the tasks finish.

        Raises
        ------
        SchedulerError
            A task cancelled by the scheduler, or one that killed every worker it was given.
        """
        distributed = _import_distributed()
        futures = [self.client.submit(fn, *args, pure=False) for args in args_list]
        try:
            for fut in distributed.as_completed(futures):
                result = fut.result()
                fut.release()
                on_result(*result)
        except distributed.client.FutureCancelledError as e:
            raise SchedulerError(f"a slab was cancelled by the Dask scheduler: {e}") from None
        except distributed.KilledWorker as e:
            raise SchedulerError(f"a slab killed every worker it was given ({e}); out of memory? "
                                 "choose a smaller --slab") from None
        finally:
            for fut in futures:
                fut.release()

    def close(self) -> None:
        client = getattr(self, "client", None)
        if client is not None:
            client.close()
        if self.cluster is not None:
            self.cluster.close()
