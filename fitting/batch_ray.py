"""Ray back end of `dig batch`: one Ray task per item, results returned to the driver.

Tasks get the item's input *bytes* and return the output files' bytes
(:func:`fitting.batch_jobs.fit_payload`), so workers on other machines need only the package
(and ``--weights``, when given), not the driver's files; the driver alone writes DIR.
"""
from __future__ import annotations

import logging

from fitting.batch_jobs import cores, failure, fit_payload

logger = logging.getLogger(__name__)


def connect(address: str):
    """``ray.init`` for ``'auto'`` (a new local cluster on this machine's cores) or an address.

    Returns:
        (ray module, whether this call started Ray and must shut it down).
    """
    try:
        import ray
    except ImportError:
        raise RuntimeError("--ray needs Ray: pip install 'dig[ray]' (or pip install ray)") from None
    if ray.is_initialized():
        return ray, False
    if address != "auto":
        _check_reachable(address)  # ray.init would retry an unreachable address for minutes
    kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=True, logging_level=logging.WARNING)
    try:
        if address == "auto":
            # a private local cluster; "auto" in ray.init would instead *join* a running one
            ray.init(num_cpus=cores(), **kw)
        else:
            ray.init(address=address, **kw)
    except Exception as e:  # noqa: BLE001 - Ray raises many types (ConnectionError, RuntimeError, ...)
        raise RuntimeError(f"--ray {address}: cannot start or join a Ray cluster ({' '.join(str(e).split())})") from None
    return ray, True


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Raise RuntimeError unless ``host:port`` (or ``ray://host:port``) accepts a TCP connection."""
    import socket

    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise RuntimeError(f"--ray {address}: expected auto, HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as e:
        raise RuntimeError(f"--ray {address}: cannot start or join a Ray cluster (nothing answers at {hostport}: "
                           f"{e.strerror or e})") from None


def ray_results(tasks, ray, threads: int):
    """Yield ``(item, result)`` for each ``(item, args of fit_payload)`` as Ray tasks finish.

    ``ray`` is the module, connected by :func:`connect`.

    Each task asks for ``threads`` CPUs, so Ray runs ``cpus // threads`` at a time per
    machine. A task whose worker dies is retried once by Ray (``max_retries=1``), then
    yields a failure; so does any task error, with its first line.
    """
    remote = ray.remote(num_cpus=threads, max_retries=1)(fit_payload)
    total_cpus = int(ray.cluster_resources().get("CPU", threads))
    limit = max(1, 2 * total_cpus // threads)  # bound the inputs held in the object store at once
    tasks, inflight, exhausted = iter(tasks), {}, False
    while not exhausted or inflight:
        while not exhausted and len(inflight) < limit:
            task = next(tasks, None)
            if task is None:
                exhausted = True
                break
            inflight[remote.remote(*task[1])] = task[0]
        if not inflight:
            continue
        ready, _ = ray.wait(list(inflight), num_returns=1)
        for ref in ready:
            name = inflight.pop(ref)
            try:
                yield name, ray.get(ref)
            except Exception as e:  # noqa: BLE001 - a lost worker or node fails this item only
                first = (str(e).strip().splitlines() or [type(e).__name__])[0]
                yield name, failure(name, f"Ray task failed: {first}")
