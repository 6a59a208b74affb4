"""Ray as a backend: the ``ray.init`` settings this project joins or starts a Ray cluster with, for the collectors'
workers (Ray actors) and for functions run as Ray tasks (the reproduction's training runs).

TorchRL's ``Collector(backend="ray")`` runs each collector worker as a Ray actor. Point it at an existing cluster
with its address (``--ray_address auto`` on a node of the cluster, ``ray://head:10001`` from outside, or the
``RAY_ADDRESS`` environment variable); without one, a local Ray starts on the loopback interface only, with the
dashboard and usage statistics off. Ray is an optional dependency: ``pip install ray==2.60.0`` (the ``ray``
extra).
"""

from __future__ import annotations

import importlib.util
import os
import secrets
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from contextlib import contextmanager

__all__ = ["BACKENDS", "UNBOUNDED_FRAMES", "ray_init_config", "ray_tasks", "require_ray"]

BACKENDS = ("process", "ray")  # collector backends: local processes (MultiSyncCollector), or Ray actors
#: ``total_frames`` of a Ray collector meant to run until its user stops: torchrl 0.15's Ray collector yields
#: nothing with ``total_frames=-1`` (the other collectors' "no limit").
UNBOUNDED_FRAMES = 2**62


def require_ray() -> None:
    """Raise a clear error if Ray is not installed."""
    if importlib.util.find_spec("ray") is None:
        raise ImportError("the ray backend needs Ray: pip install ray==2.60.0 (this project's 'ray' extra)")


def ray_init_config(address: str | None = None, *, num_cpus: int | None = None,
                    temp_dir: str | None = None) -> dict:
    """``ray.init`` keyword arguments: join the cluster at ``address`` (default ``RAY_ADDRESS``, if set), else a
    local Ray on 127.0.0.1 with ``num_cpus`` CPUs, writing its session files under ``temp_dir`` (Ray's default:
    /tmp/ray, or ``RAY_TMPDIR``) and authenticating with a token of this process (``RAY_AUTH_TOKEN``, unless
    set). Usage statistics are switched off in both cases (``RAY_USAGE_STATS_ENABLED=0``)."""
    require_ray()
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    address = address or os.environ.get("RAY_ADDRESS") or None
    quiet = {"log_to_driver": False, "logging_level": "warning"}
    if address is not None:
        return {"address": address, **quiet}
    # The local Ray's authentication token lives in this process's environment (one per process, inherited by
    # the Ray it starts), so that it writes no ~/.ray/auth_token, and every Ray this process starts takes the
    # token its driver cached from the first.
    os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(32))
    config = {"_node_ip_address": "127.0.0.1", "include_dashboard": False, "num_cpus": num_cpus, **quiet}
    if temp_dir is not None:
        config["_temp_dir"] = str(temp_dir)
    return config


@contextmanager
def ray_tasks(ray_init: dict) -> Iterator[Callable[..., Future]]:
    """``submit(fn, *args)``: run ``fn(*args)`` as a Ray task holding one CPU, as a ``concurrent.futures.Future``.
    Joins the running Ray, else calls ``ray.init(**ray_init)`` and shuts that Ray down on exit. ``fn`` must be
    importable by the workers (a module-level function of this project)."""
    require_ray()
    import ray

    started = not ray.is_initialized()
    if started:
        ray.init(**ray_init)
    remote = {}

    def submit(fn: Callable, *args) -> Future:
        if fn not in remote:
            remote[fn] = ray.remote(num_cpus=1, max_retries=0)(fn)
        return remote[fn].remote(*args).future()

    try:
        yield submit
    finally:
        if started:
            ray.shutdown()
