"""The capture daemon: one long-running process owns the board, queues sweep plans,
captures them one after the other and decomposes each completed sweep in a worker
process while the next one is captured.

The parts, one module each:

- :mod:`~mpitof.daemon.server`: start-up and shut-down (lock, socket, uvicorn,
  signals, systemd notifications); ``mpitof daemon`` calls :func:`run_daemon`;
  the listeners are bound by :mod:`~mpitof.daemon.sockets` and capped by
  :mod:`~mpitof.daemon.connections`;
- :mod:`~mpitof.daemon.app`: the FastAPI application (HTTP + JSON control API),
  behind the guards of :mod:`~mpitof.daemon.middleware`;
- :mod:`~mpitof.daemon.service`: the facade over the queue (:mod:`~mpitof.daemon.jobqueue`,
  :mod:`~mpitof.daemon.jobstate`), the device owner (:mod:`~mpitof.daemon.device`), the
  capture thread (:mod:`~mpitof.daemon.runner`) and the solver hand-off (:mod:`~mpitof.daemon.solving`);
- :mod:`~mpitof.daemon.worker`: the solver process;
- :mod:`~mpitof.daemon.state`: the journal of sweep plans, for a restart;
- :mod:`~mpitof.daemon.models`: request and response models;
- :mod:`~mpitof.daemon.security`: peer credentials, bearer token, output paths;
- :mod:`~mpitof.daemon.lock`, :mod:`~mpitof.daemon.notify`,
  :mod:`~mpitof.daemon.metrics`, :mod:`~mpitof.daemon.logs`;
- :mod:`~mpitof.daemon.client`: an HTTP client over the Unix socket.

``docs/daemon.md`` describes the API, the files and the behaviour under faults.
"""

from __future__ import annotations

#: File name of the control socket inside ``[daemon] socket_directory``.
SOCKET_NAME = "mpitof.sock"
#: Prefix of every API route except ``/metrics`` and ``/openapi.json``.
API_PREFIX = "/v1"
