"""The ``hybridcal`` console script: the core's commands plus ``serve`` and ``token create``
(contract §5). The web service is imported only by these two, so the core's commands stay fast
and free of web dependencies."""

from __future__ import annotations

import argparse
import sys

from calib_core.cli import main as core_main
from calib_core.errors import InputError


def _settings(args: argparse.Namespace):
    from pathlib import Path

    from pydantic import ValidationError

    from app.settings import Settings

    overrides = {}
    for key in ("host", "port", "viewer_port", "data_dir", "db", "database_url", "robot_serial", "robot_config",
                "camera_source", "stereo_calibration"):  # fmt: skip
        v = getattr(args, key, None)
        if v is not None:
            overrides[key] = Path(v) if key in ("data_dir", "db", "robot_config", "stereo_calibration") else v
    if getattr(args, "sim", False):
        overrides["sim"] = True
    if getattr(args, "sim_arm_errors", None) is not None:
        overrides["sim_arm_errors"] = args.sim_arm_errors
    for key in ("igtl_port", "igtl_host"):  # serve --igtl-port P [--igtl-host H]: the OpenIGTLink bridge
        if getattr(args, key, None) is not None:
            overrides[key] = getattr(args, key)
    if getattr(args, "board", None) is not None:  # serve --board charuco ...: the platform's board
        from calib_core.cli import charuco_from_options

        spec = charuco_from_options(args)
        if spec is not None:
            overrides["pattern"] = spec.to_json()
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:  # one line: the first offending setting and why
        e = exc.errors()[0]
        raise InputError(f"bad setting {'.'.join(map(str, e['loc']))}: {e['msg']}") from None
    if settings.pattern is not None:  # HYBRIDCAL_PATTERN or --board: refused here, in one line, not at start-up
        from calib_core.formats import default_robot_description, parse_robot

        parse_robot({**default_robot_description(), "pattern": settings.pattern})
    real = {"robot_serial": "--robot-serial", "camera_source": "--camera"}
    if settings.sim and (devices := [flag for name, flag in real.items() if getattr(settings, name)]):
        # --sim with a real device configured (a flag, or HYBRIDCAL_ROBOT_SERIAL left in the environment):
        # which robot moves must never be a guess.
        raise InputError(f"--sim drives the simulated robot and camera: drop {' and '.join(devices)} or --sim")
    if settings.sim_occluders and (settings.pattern or {}).get("type") != "charuco":
        raise InputError("sim_occluders draw hands over a ChArUco board: configure one (--board charuco ...)")
    return settings


# For requests in flight; then the lifespan's stop: ticks 0.5 s, tracking 1 s, viewer 1 s at worst: under 5 s.
GRACEFUL_SHUTDOWN_S = 2


def _cmd_serve(args: argparse.Namespace) -> int:
    """Run the service until SIGINT or SIGTERM (to the process or its group), then stop it within 5 s.

    Until the server runs, a signal ends the process as it ends any program (no KeyboardInterrupt
    traceback from an import). Then the server shuts down gracefully and the process ends *by
    that signal* (systemd counts that as a clean stop; a shell shows 128 + signal)."""
    import os
    import signal

    def end_by(signum: int) -> None:
        """End the process as ``signum``'s default action does. PID 1 (a container without an
        init) is spared default actions by the kernel: then exit with 128 + signum."""
        signal.signal(signum, signal.SIG_DFL)
        signal.raise_signal(signum)
        os._exit(128 + signum)

    # Until the server runs there is nothing to stop: a signal ends the process at once. (Neither
    # Python's KeyboardInterrupt, a traceback from whatever import it hit, nor SIG_DFL, which PID 1
    # would ignore.) No locks, no flush here: it may interrupt anything.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: end_by(signum))
    settings = _settings(args)
    if not settings.sim:  # the devices first, before the web stack's imports (~3 s): one line naming what is missing
        from app.hardware import HardwareError, probe_devices

        try:
            probe_devices(settings)
        except HardwareError as exc:
            raise InputError(str(exc)) from None
    import asyncio
    import logging

    import uvicorn

    from app.hardware import HardwareError
    from app.main import create_app
    from app.viewer import PortInUse, check_port_free

    try:
        check_port_free(settings.host, settings.port)
        if settings.viewer_port:
            check_port_free("127.0.0.1", settings.viewer_port)  # viser binds loopback only (/viewer/ proxies it)
        if settings.igtl_port:
            check_port_free(settings.igtl_host, settings.igtl_port)
    except (PortInUse, HardwareError) as exc:
        raise InputError(str(exc)) from None
    from app.db import open_database

    # Opened (and migrated) once before the service starts: a database that cannot be is one line
    # here (DatabaseUnavailable), not a traceback from the service's startup. It stays open: it
    # holds this process's claim on the robot (one service per robot and database; RobotInUse).
    claim = open_database(settings.url)
    claim.claim(settings.robot_id)
    if args.create_tokens:
        from app.auth import create_token

        db = open_database(settings.url)
        for role in ("observer", "technician", "surgeon", "admin"):
            sys.stderr.write(f"  {role:<11} token: {create_token(db, role, label=f'{role} (serve --create-tokens)')}\n")
        db.close()
    viewer = (
        f"3D viewer on http://{settings.host}:{settings.port}/viewer/ "
        f"(viser on 127.0.0.1:{settings.viewer_port}, behind the service's tokens)"
        if settings.viewer_port
        else "no 3D viewer (--viewer-port 0)"
    )
    devices = " (simulated robot and camera)" if settings.sim else f" (robot on {settings.robot_serial})"
    sys.stderr.write(
        f"hybridcal: dashboard and API on http://{settings.host}:{settings.port}/ (OpenAPI: /docs), {viewer}{devices}\n"
    )
    if settings.igtl_port is not None:
        where = f"{settings.igtl_host}:{settings.igtl_port}"
        sys.stderr.write(f"hybridcal: OpenIGTLink bridge (3D Slicer, PLUS) on {where}\n")
    server: uvicorn.Server | None = None
    app = create_app(settings, stop_requested=lambda: server is not None and server.should_exit)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        workers=1,
        log_level="warning",
        timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,  # an open request or stream cannot hold the stop
    )
    server = uvicorn.Server(config)
    caught: list[int] = []

    def cancelled_at_shutdown(record: logging.LogRecord) -> bool:
        # uvicorn logs the requests it cancels after the graceful timeout with a traceback of the
        # CancelledError it raised itself: one line says it.
        if record.exc_info and isinstance(record.exc_info[1], asyncio.CancelledError) and server.should_exit:
            record.msg, record.args, record.exc_info, record.exc_text = (
                "a request still running after the %d s graceful timeout was cancelled",
                (GRACEFUL_SHUTDOWN_S,),
                None,
                None,
            )
        return True

    logging.getLogger("uvicorn.error").addFilter(cancelled_at_shutdown)

    def on_signal(signum: int, frame) -> None:
        # Only flags (a signal handler must not take locks). uvicorn puts its own handler in place
        # while it serves, and afterwards re-raises the signals it caught on this one.
        caught.append(signum)
        server.handle_exit(signum, frame)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)

    async def serve() -> None:
        await server.serve()
        if caught:
            # Stopped and closed (runtime, viewer, database): end here, by the signal. asyncio's
            # teardown would wait for the threads of handlers still running (a solve), unbounded.
            logging.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
            end_by(caught[0])

    with asyncio.Runner(loop_factory=config.get_loop_factory()) as runner:
        runner.run(serve())
    claim.close()
    return 0


def _cmd_token_create(args: argparse.Namespace) -> int:
    from sqlalchemy.engine import make_url

    from app.auth import ROLES, create_token
    from app.db import open_database

    if args.role not in ROLES:
        raise InputError(f"unknown role {args.role!r}: choose one of {', '.join(ROLES)}")
    settings = _settings(args)
    db = open_database(settings.url)
    try:
        sys.stdout.write(create_token(db, args.role, label=args.label or "") + "\n")
    finally:
        db.close()
    where = make_url(settings.url).render_as_string(hide_password=True)  # a server URL's password stays out of logs
    sys.stderr.write(f"hybridcal: a new {args.role} token (shown once; stored hashed in {where})\n")
    return 0


def _cmd_token_list(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    from app.db import ApiToken, open_database

    db = open_database(_settings(args).url)
    try:
        with db.session() as s:
            for t in s.scalars(select(ApiToken).order_by(ApiToken.id)):
                state = "revoked" if t.revoked else "active"
                sys.stdout.write(f"{t.id}\t{t.role}\t{state}\t{t.created_at.isoformat()}\t{t.label}\n")
    finally:
        db.close()
    return 0


def _cmd_token_revoke(args: argparse.Namespace) -> int:
    from app.db import ApiToken, open_database

    db = open_database(_settings(args).url)
    try:
        with db.session() as s:
            t = s.get(ApiToken, args.id)
            if t is None:
                raise InputError(f"no token with id {args.id} (see: hybridcal token list)")
            t.revoked = True
    finally:
        db.close()
    sys.stderr.write(f"hybridcal: token {args.id} revoked\n")
    return 0


def add_service_commands(sub) -> None:
    p = sub.add_parser("serve", help="the dashboard service (REST API, live events, 3D viewer)")
    p.add_argument("--host", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="API and dashboard port (default 8000)")
    p.add_argument("--viewer-port", type=int, help="viser 3D viewer port (default 8080; 0: none)")
    p.add_argument("--db", help="SQLite database file (default DATA_DIR/hybridcal.sqlite3)")
    p.add_argument("--data-dir", help="folder for the database and captured images (default ./data)")
    p.add_argument("--database-url", help="SQLAlchemy URL instead of --db, e.g. postgresql+psycopg://…")
    p.add_argument("--sim", action="store_true", help="simulated robot, camera and handles")
    p.add_argument(
        "--sim-arm-errors",
        type=float,
        metavar="SCALE",
        help="the simulated arm's kinematic errors and backlash, a scale on issue 12's magnitudes "
        "(0: a perfect arm; default 0.1, see docs/motion.md)",
    )
    p.add_argument("--robot-serial", metavar="PORT", help="the robot controller's serial port (without --sim)")
    p.add_argument(
        "--robot-config", metavar="FILE", help="the SCORBOT adapter's config (default: the ER-4u's, docs/hardware.md)"
    )
    p.add_argument(
        "--camera",
        dest="camera_source",
        metavar="SOURCE",
        help="the stereo camera without --sim: device:L,R (two UVC cameras), device:N (side by side), folder:PATH",
    )
    p.add_argument("--stereo", dest="stereo_calibration", metavar="FILE", help="the camera's stereo calibration")
    p.add_argument("--create-tokens", action="store_true", help="print a new token for every role first")
    p.add_argument(
        "--igtl-port", type=int, help="OpenIGTLink bridge port for 3D Slicer / PLUS (usually 18944; default: off)"
    )
    p.add_argument("--igtl-host", help="OpenIGTLink bridge bind address (default 127.0.0.1)")
    from calib_core.cli import add_charuco_options

    add_charuco_options(p, square=True)  # --board charuco --dictionary D --squares-x C --squares-y R ...
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser("token", help="API tokens")
    tsub = p.add_subparsers(dest="token_command", required=True, parser_class=type(p))
    t = tsub.add_parser("create", help="print a new API token for a role (shown once)")
    t.add_argument("--role", required=True, help="observer, technician, surgeon or admin")
    t.add_argument("--label", help="who or what the token is for")
    t.add_argument("--db", help="SQLite database file (default DATA_DIR/hybridcal.sqlite3)")
    t.add_argument("--data-dir", help="data folder (default ./data)")
    t.add_argument("--database-url", help="SQLAlchemy URL instead of --db")
    t.set_defaults(func=_cmd_token_create)
    for name, func, doc in (("list", _cmd_token_list, "list tokens (id, role, state, created, label)"),
                            ("revoke", _cmd_token_revoke, "revoke a token by id")):  # fmt: skip
        t = tsub.add_parser(name, help=doc)
        if name == "revoke":
            t.add_argument("id", type=int)
        t.add_argument("--db", help="SQLite database file (default DATA_DIR/hybridcal.sqlite3)")
        t.add_argument("--data-dir", help="data folder (default ./data)")
        t.add_argument("--database-url", help="SQLAlchemy URL instead of --db")
        t.set_defaults(func=func)


def main(argv: list[str] | None = None) -> int:
    return core_main(argv, extend=add_service_commands)


if __name__ == "__main__":
    sys.exit(main())
