"""Ray for the sweep and the study: started here or joined, the tasks' results as they finish."""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterable, Iterator

from tqdm import tqdm


def as_finished(
    function: Callable,
    jobs: Iterable[tuple],
    address: str,
    error: type[Exception],
    desc: str,
    gpu: bool = False,
    sigterm_interrupts: bool = False,
) -> Iterator:
    """`function(*job)` for every job as a Ray task of one CPU (and one GPU, with `gpu`, where the
    cluster has one), each result as its task finishes, counted on a progress bar (`desc`) once
    Ray has started. `address`: `local` (a Ray instance on this machine, started here), `auto`
    or `host:port` (a cluster's). Ray is shut down when the results end or the caller stops
    taking them (an exception, Ctrl-C); with `sigterm_interrupts`, SIGTERM raises
    KeyboardInterrupt here as Ctrl-C does (`ray.init` installs a handler that exits the
    process). Without Ray installed, `error` says how to install it."""
    try:
        import ray
    except ImportError:
        raise error("--ray needs Ray: pip install -e '.[sweep]'") from None
    if address == "local":
        ray.init(include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
    previous = signal.getsignal(signal.SIGTERM)
    if sigterm_interrupts:
        signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        gpus = 1 if gpu and ray.cluster_resources().get("GPU", 0) >= 1 else 0
        remote = ray.remote(num_cpus=1, num_gpus=gpus)(function)
        pending = [remote.remote(*job) for job in jobs]
        with tqdm(total=len(pending), desc=desc, unit="run") as progress:
            while pending:
                finished, pending = ray.wait(pending, num_returns=1)
                progress.update()
                yield ray.get(finished[0])
    finally:
        signal.signal(signal.SIGTERM, previous)
        ray.shutdown()
