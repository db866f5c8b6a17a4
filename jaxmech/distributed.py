"""Several processes (hosts) under ``jax.distributed``: start-up, agreement, global batches.

A Monte-Carlo study or a robust tuning run spans every device of every process: the batch
is one global array over a 1-D mesh of ``jax.devices()`` (each process simulates only the
plants on its own devices), per-sample results are gathered to every process
(:func:`to_host`) and a batch loss is one ``jit`` whose sum is the all-reduce.  Only process 0
writes files (:func:`is_writer`); the output folder must be on a filesystem every process
sees (checked, :func:`agree`).

:func:`initialize` starts the runtime after a rendezvous of its own on the coordinator's port,
so that bad starts end with a ``ValueError`` naming the cause instead of the runtime's abort:
a coordinator that cannot be reached within ``timeout`` (the peers' side), peers that do not
come (process 0's side), a port already taken, two processes with one id, processes that
disagree on the number of processes or on the study (a hash of its settings).

:func:`agree` turns a local check into a collective one: every process passes its error (or
``None``) and every process raises the first, so that no process waits forever in a
collective for one that stopped.  :func:`check_same` refuses processes whose configuration
hashes differ.
"""

from __future__ import annotations

import json
import math
import os
import socket
import time

import numpy as np

DEFAULT_TIMEOUT = 300.0
"""Seconds :func:`initialize` waits for every process to reach the coordinator (JAX's own default)."""

HEARTBEAT_SECONDS = 100
"""After this long without a heartbeat from a process (killed, say) the runtime ends the others."""

_ERROR_BYTES = 512


def parse_address(address: str) -> tuple[str, int]:
    """``"HOST:PORT"`` → ``(host, port)``; ``ValueError`` naming the text unless it is one."""
    host, sep, port = str(address).rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"coordinator address {address!r} must look like HOST:PORT, e.g. 10.0.0.1:1234 "
                         "(a port in 1-65535)")
    return host, int(port)


def check_layout(num_processes, process_id) -> None:
    """``ValueError`` unless ``0 <= process_id < num_processes``, both integers."""
    if not (isinstance(num_processes, (int, np.integer)) and num_processes >= 1):
        raise ValueError(f"num_processes={num_processes!r} must be an integer >= 1")
    if not (isinstance(process_id, (int, np.integer)) and 0 <= process_id < num_processes):
        raise ValueError(f"process_id={process_id!r} must be an integer in 0 … {num_processes - 1} "
                         f"(num_processes={num_processes})")


def initialize(coordinator: str, num_processes: int, process_id: int, *, config_hash: str = "",
               timeout: float = DEFAULT_TIMEOUT) -> None:
    """Meet the other processes on ``coordinator`` (process 0 listens there), then ``jax.distributed.initialize``.

    Call before any JAX computation.  ``config_hash`` (any string, e.g. of the command's settings)
    must be the same in every process; a process whose hash differs is refused, in every process,
    before any work.  Raises ``ValueError`` (every bad start listed in the module docstring) within
    about ``timeout`` seconds.  With ``num_processes == 1`` nothing is started.
    """
    check_layout(num_processes, process_id)
    host, port = parse_address(coordinator)
    if not (math.isfinite(timeout) and timeout > 0):
        raise ValueError(f"timeout={timeout} must be > 0 [s]")
    if num_processes == 1:
        return
    hello = {"process_id": int(process_id), "num_processes": int(num_processes), "hash": str(config_hash)}
    if process_id == 0:
        _serve(port, hello, timeout, coordinator)
    else:
        _join(host, port, hello, timeout, coordinator)
    import jax

    try:  # CPU collectives between processes (the default from some JAX version on; an error before it)
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except (AttributeError, KeyError, ValueError):  # pragma: no cover - versions without the option
        pass
    jax.distributed.initialize(coordinator, int(num_processes), int(process_id),
                               initialization_timeout=max(1, math.ceil(timeout)),
                               heartbeat_timeout_seconds=HEARTBEAT_SECONDS)


def _send(conn, obj) -> None:
    conn.sendall((json.dumps(obj) + "\n").encode())


def _receive(conn, deadline) -> dict:
    data = b""
    while not data.endswith(b"\n"):
        conn.settimeout(max(0.01, deadline - time.monotonic()))
        part = conn.recv(4096)
        if not part:
            raise ConnectionError("closed")
        data += part
    return json.loads(data)


def _serve(port, hello, timeout, address) -> None:
    """Process 0: accept the other ``n - 1`` processes' hellos, check them together, answer each."""
    n = hello["num_processes"]
    deadline = time.monotonic() + timeout
    try:
        server = socket.create_server(("", port), reuse_port=False)
    except OSError as exc:
        raise ValueError(f"process 0 cannot listen on the coordinator port {port} ({exc.strerror}); "
                         "is another run using it? choose another --coordinator port") from None
    peers = {}
    error = None
    try:
        while len(peers) < n - 1 and error is None:
            server.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                conn, _ = server.accept()
            except TimeoutError:
                error = (f"only {len(peers) + 1} of {n} processes reached the coordinator {address} within "
                         f"{timeout:g} s (start every process, with the same --coordinator)")
                break
            try:
                peer = _receive(conn, deadline)
            except (OSError, ValueError):
                conn.close()  # not one of ours (a port scanner, a stray client): ignore it
                continue
            i = peer.get("process_id")
            if peer.get("num_processes") != n:
                error = (f"process {i} was started with {peer.get('num_processes')} processes, process 0 with {n}: "
                         "give every process the same --num-processes")
            elif i in peers:
                error = f"two processes were started with process id {i}: give each a different --process-id"
            elif peer.get("hash") != hello["hash"]:
                error = (f"process {i} was started with other settings than process 0 (config hash {peer.get('hash')} "
                         f"against {hello['hash']}): start every process with the same arguments")
            peers[i] = conn
        for conn in peers.values():
            try:
                _send(conn, {"ok": error is None, "error": error})
                if error is None:
                    _receive(conn, time.monotonic() + timeout)  # the peer hangs up first (no TIME_WAIT on this port)
            except (OSError, ValueError):
                pass
    finally:
        for conn in peers.values():
            conn.close()
        server.close()
    if error is not None:
        raise ValueError(error)


def _join(host, port, hello, timeout, address) -> None:
    """A process other than 0: reach the coordinator (retrying until ``timeout``), say hello, await the verdict."""
    deadline = time.monotonic() + timeout
    last = None
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            reason = f" ({last})" if last else ""
            raise ValueError(f"cannot reach the coordinator {address} within {timeout:g} s{reason}: is process 0 "
                             "running on that host, and the port open between the hosts?")
        try:
            conn = socket.create_connection((host, port), timeout=min(remaining, 5.0))
        except socket.gaierror as exc:
            raise ValueError(f"coordinator host {host!r} is unknown ({exc.strerror})") from None
        except OSError as exc:
            last = exc.strerror or type(exc).__name__
            time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
            continue
        try:
            _send(conn, hello)
            # process 0 answers once every process has arrived: wait for it as long as it waits for them
            verdict = _receive(conn, time.monotonic() + 2 * timeout)
        except (OSError, ValueError) as exc:
            conn.close()
            raise ValueError(f"the coordinator {address} hung up during the start-up ({exc}); see process 0's error") from None
        conn.close()
        if not verdict.get("ok"):
            raise ValueError(verdict.get("error") or "the coordinator refused this process")
        return


def process_count() -> int:
    import jax

    return jax.process_count()


def is_writer() -> bool:
    """Whether this process writes the files (process 0)."""
    import jax

    return jax.process_index() == 0


def agree(error: str | None, error_type: type = ValueError) -> None:
    """Raise ``error_type`` in every process if any process passes an error (the lowest process's first).

    One process: raise ``error`` if there is one.  Several: an all-gather of the messages, so that a
    check that fails on one process stops all of them together.
    """
    import jax

    if jax.process_count() == 1:
        if error:
            raise error_type(error)
        return
    from jax.experimental import multihost_utils

    text = (error or "").encode()[:_ERROR_BYTES]
    local = np.zeros(_ERROR_BYTES + 1, np.int32)
    local[0] = len(text)
    local[1:1 + len(text)] = np.frombuffer(text, np.uint8)
    everyone = np.asarray(multihost_utils.process_allgather(local)).reshape(jax.process_count(), -1)
    for k, row in enumerate(everyone):
        if row[0]:
            message = bytes(row[1:1 + row[0]].astype(np.uint8)).decode(errors="replace")
            raise error_type(message if k == jax.process_index() else f"process {k}: {message}")


def check_same(config_hash: str, what: str) -> None:
    """Refuse (``ValueError`` in every process) unless every process passes the same ``config_hash``."""
    import jax

    if jax.process_count() == 1:
        return
    from jax.experimental import multihost_utils

    digits = np.array([int(config_hash[k:k + 4] or "0", 16) for k in range(0, 16, 4)], np.int32)
    everyone = np.asarray(multihost_utils.process_allgather(digits)).reshape(jax.process_count(), -1)
    differ = [k for k in range(len(everyone)) if not np.array_equal(everyone[k], everyone[0])]
    if differ:
        raise ValueError(f"process {differ[0]} was started with another {what} than process 0 (its configuration "
                         "hash differs): start every process with the same settings")


def broadcast(values: np.ndarray) -> np.ndarray:
    """Process 0's ``values`` in every process (the same shape and dtype everywhere)."""
    import jax

    if jax.process_count() == 1:
        return np.asarray(values)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.broadcast_one_to_all(np.asarray(values)))


def barrier(name: str) -> None:
    """Wait until every process gets here."""
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def to_global(tree, sharding):
    """Place host values (the same in every process: draws are deterministic) on a global sharding."""
    import jax

    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    return jax.tree_util.tree_map(
        lambda x: jax.make_array_from_callback(np.shape(x), sharding, lambda idx, x=np.asarray(x): x[idx]), tree)


def to_host(tree):
    """Numpy copies of (global) arrays in every process: an all-gather over processes, a copy in one."""
    import jax

    if jax.process_count() == 1:
        return jax.tree_util.tree_map(np.asarray, tree)
    from jax.experimental import multihost_utils

    def one(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable or x.is_fully_replicated:
            return np.asarray(x)
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    return jax.tree_util.tree_map(one, tree)


def shared_dir(path):
    """``Path(path)``: process 0 creates it (``ValueError`` where it cannot) and every other process checks that it
    sees it; an error in any process is raised in all of them (:func:`agree`)."""
    from pathlib import Path

    from .io import ensure_writable_dir

    error = None
    if is_writer():
        try:
            ensure_writable_dir(path)
        except ValueError as exc:
            error = str(exc)
    agree(error)
    agree(None if is_writer() else visible_dir(path))
    return Path(path)


def visible_dir(path, what="output folder") -> str | None:
    """``None`` if ``path`` is a folder here, else the error a process that cannot see process 0's folder raises."""
    if os.path.isdir(path):
        return None
    import jax

    return (f"process {jax.process_index()} cannot see the {what} {str(path)!r} that process 0 created: put it on a "
            "filesystem every process shares")
