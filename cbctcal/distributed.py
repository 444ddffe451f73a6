"""Slabs of a reconstruction as Dask tasks (``cbctcal reconstruct --scheduler``).

``local:N`` starts a :class:`dask.distributed.LocalCluster` of N single-threaded worker processes
(numba then runs cores / N threads in each); ``tcp://HOST:PORT`` connects to a running scheduler
(its workers keep their own numba threads). Dask is an optional extra (``pip install cbctcal[dask]``)
imported only here, only when a scheduler is asked for. A worker lost mid-run is Dask's to handle:
the scheduler reruns its tasks elsewhere (up to ``distributed.scheduler.allowed-failures`` times),
and since a slab is a pure function of the filtered projections the output is the same.

Before a ``tcp://`` scheduler is used, :func:`probe_scheduler` talks to it under one deadline
(:data:`CONNECT_TIMEOUT_S`: connecting, distributed's handshake and an ``identity`` request, which
distributed's own ``Client`` timeout does not all bound): a listener that never speaks, answers
bytes that are not Dask's protocol, or is a worker is refused in one line before any work.
"""

from __future__ import annotations

import os
import re
import threading
from typing import Callable

from .errors import CbctcalError


class SchedulerError(CbctcalError):
    """A --scheduler that cannot be used: dask missing, a malformed address, an unreachable scheduler."""


#: Seconds a ``tcp://`` scheduler has to accept the connection, answer distributed's handshake and
#: say who it is (:func:`probe_scheduler`); the same bound for the client's connection.
CONNECT_TIMEOUT_S = 10.0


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
        Another form, a number of local workers outside 1 to 1024, or a port outside 1 to 65535.
    """
    m = re.fullmatch(r"local:([0-9]{1,4})", spec.strip())  # ASCII digits only: a fullwidth 1 is not 1
    if m:
        n = int(m.group(1))
        if not 1 <= n <= 1024:
            raise SchedulerError(f"--scheduler {spec}: between 1 and 1024 local workers")
        return "local", n
    m = re.fullmatch(r"tcp://[^\s:/]+:([0-9]{1,5})", spec.strip())
    if m:
        if not 1 <= int(m.group(1)) <= 65535:
            raise SchedulerError(f"--scheduler {spec}: a port is between 1 and 65535")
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


async def _identity(address: str, timeout: float):
    """Connect, handshake, ask ``identity``; the caller bounds the whole with ``timeout``."""
    from distributed.comm import connect

    comm = await connect(address, timeout=timeout)
    try:
        await comm.write({"op": "identity", "reply": True})
        return await comm.read()
    finally:
        comm.abort()


def _resolved(address: str) -> str:
    """``tcp://HOST:PORT`` with HOST as a numeric address (resolved here, so that no resolver thread of
    the event loop is left waiting on a name server)."""
    import socket

    host, _, port = address[len("tcp://"):].rpartition(":")
    info = socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)
    family, _, _, _, sockaddr = info[0]
    ip = sockaddr[0]
    return f"tcp://[{ip}]:{port}" if family == socket.AF_INET6 else f"tcp://{ip}:{port}"


def probe_scheduler(address: str, timeout: float | None = None) -> dict:
    """Check that a Dask scheduler answers at ``address``, within ``timeout`` seconds in all.

    The name is resolved, the connection made, distributed's handshake exchanged and the server asked
    its ``identity``, in a thread of its own under one deadline: a listener that accepts and never
    speaks cannot hold the command, and one that answers something else (an HTTP server, bytes that
    distributed's protocol would read as exabytes to allocate) is refused, as is a worker's address.

    Parameters
    ----------
    address : str
        ``tcp://HOST:PORT`` (:func:`parse_scheduler`).
    timeout : float, optional
        Seconds (default :data:`CONNECT_TIMEOUT_S`).

    Returns
    -------
    dict
        The scheduler's ``identity`` (``type`` is ``"Scheduler"``).

    Raises
    ------
    SchedulerError
        Dask not installed, a name that does not resolve, nothing listening, no answer within
        ``timeout``, an answer that is not Dask's protocol, or a server that is not a scheduler.
    """
    import asyncio
    import socket

    _import_distributed()
    timeout = CONNECT_TIMEOUT_S if timeout is None else float(timeout)
    where = f"--scheduler {address}"
    out: dict = {}

    def work():
        out["phase"] = "resolving"
        try:
            numeric = _resolved(address)
        except BaseException as e:  # noqa: BLE001 - gaierror, or a name the IDNA codec refuses
            out["resolve"] = e
            return
        out["phase"] = "talking"
        try:  # connecting gives up (an OSError) before the whole deadline: a refused port reads as such
            out["reply"] = asyncio.run(asyncio.wait_for(_identity(numeric, 0.8 * timeout), timeout))
        except BaseException as e:  # noqa: BLE001 - every failure is reported by the caller
            out["error"] = e

    t = threading.Thread(target=work, name="cbctcal-scheduler-probe", daemon=True)
    t.start()
    t.join(timeout + 1.0)
    e = out.get("error")
    if t.is_alive() and out.get("phase") == "resolving":
        raise SchedulerError(f"{where}: the host name did not resolve within {timeout:g} s")
    if t.is_alive() or isinstance(e, (asyncio.TimeoutError, TimeoutError)):
        raise SchedulerError(f"{where}: no answer within {timeout:g} s (something accepts connections there, "
                             "but no Dask scheduler answered)")
    if "resolve" in out:
        r = out["resolve"]
        raise SchedulerError(f"{where}: cannot resolve the host name "
                             f"({(r.strerror if isinstance(r, socket.gaierror) else None) or _one_line(r)})")
    if isinstance(e, OSError):  # refused, reset, closed during the handshake (distributed's CommClosedError)
        raise SchedulerError(f"{where}: cannot reach the Dask scheduler ({_one_line(e)})")
    if e is not None:  # what distributed's protocol makes of bytes that are not its own
        raise SchedulerError(f"{where}: not a Dask scheduler (its answer is not Dask's protocol: "
                             f"{type(e).__name__.lstrip('_')})")
    reply = out.get("reply")
    kind = reply.get("type") if isinstance(reply, dict) else None
    if kind in ("Worker", "Nanny"):
        raise SchedulerError(f"{where}: a Dask worker, not a scheduler; give the scheduler's address")
    if kind != "Scheduler":
        raise SchedulerError(f"{where}: not a Dask scheduler (it answered as {str(kind)[:40]!r})")
    return reply


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split()) or type(e).__name__
    return text if len(text) <= 200 else text[:197] + "..."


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
                probe_scheduler(arg)  # one deadline for the whole conversation, before the client's
                self.client = distributed.Client(arg, timeout=f"{CONNECT_TIMEOUT_S:g}s")
        except SchedulerError:
            self.close()
            raise
        except Exception as e:  # a scheduler that stopped answering between the probe and the client
            self.close()
            raise SchedulerError(f"--scheduler {spec}: cannot use the Dask scheduler ({type(e).__name__}: "
                                 f"{_one_line(e)})") from None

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
