"""A stand-alone study logging server: the study router on a minimal app, served by uvicorn.

    python -m server.study.logserver --database-url sqlite:///study.db [--host 127.0.0.1] [--port 0]

Prints ``LISTENING <port>`` once the socket accepts connections (``--port 0``: a free port). Remote clients
(loopback only: this process has no token check) start sessions and post sample batches (``POST /api/study/sessions/{id}/samples``); each batch is answered only
after its transaction has committed. The durability test runs this, SIGKILLs it at random moments and checks
that no acknowledged sample is ever missing.
"""

from __future__ import annotations

import argparse
import socket
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m server.study.logserver", description=__doc__.splitlines()[0])
    ap.add_argument("--database-url", required=True, help="study database URL (required)")
    ap.add_argument("--host", default="127.0.0.1", help="loopback interface to bind (default: 127.0.0.1)")
    ap.add_argument("--port", type=int, default=0, help="TCP port; 0 picks a free one (default: 0)")
    args = ap.parse_args(argv)

    if args.host not in ("127.0.0.1", "localhost", "::1"):
        ap.error("the logging server has no token check: bind it to loopback only")
    import uvicorn

    from server.study.api import make_app
    from server.study.recorder import StudyRecorder
    from server.study.store import StudyStore

    store = StudyStore(args.database_url)
    recorder = StudyRecorder(store, close_orphans=True)
    app = make_app(store, recorder, auth=False)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((args.host, args.port))
    sock.listen(128)
    print(f"LISTENING {sock.getsockname()[1]}", flush=True)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off"))
    try:
        server.run(sockets=[sock])
    finally:
        recorder.close()
        store.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
