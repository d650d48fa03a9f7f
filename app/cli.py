"""The ``locus`` command: serve, demo, simulate, deploy, fingerprints, eval, dataset, anchors."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from pathlib import Path

log = logging.getLogger("locus")


def _settings(args: argparse.Namespace):
    from app.config import Settings

    overrides = {}
    for name in ("database_url", "host", "port", "workers", "role"):
        value = getattr(args, name, None)
        if value is not None:
            overrides[name] = value
    return Settings(**overrides)


def _export_env(settings) -> None:
    """Hand settings to uvicorn's worker processes, which build their own app."""
    for name, value in settings.model_dump().items():
        if value is not None:
            os.environ[f"LOCUS_{name.upper()}"] = str(value)


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    settings = _settings(args)
    # Reach and migrate the database once, here: a wrong URL or a missing database is one clear
    # line and a non-zero exit, not a traceback from every worker.
    _database(args).dispose()
    _export_env(settings)
    if settings.workers > 1 and not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        # Workers write their metrics where every worker can read them all (app.metrics).
        import tempfile

        os.environ["PROMETHEUS_MULTIPROC_DIR"] = tempfile.mkdtemp(prefix="locus-metrics-")
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        from app import metrics

        metrics.reset_process_files()
    if settings.workers > 1 and settings.database_url.startswith("sqlite"):
        log.warning("several workers on SQLite serialise their writes; PostgreSQL scales better")
    if settings.workers > 1 and not settings.redis_url:
        log.warning("several workers without LOCUS_REDIS_URL: a websocket sees only its own worker's fixes")
    print(f"Locus on http://{settings.host}:{settings.port}/  (database: {_safe_url(settings.database_url)})", flush=True)
    uvicorn.run(
        "app.main:create_app", factory=True, host=settings.host, port=settings.port,
        workers=settings.workers, log_level=settings.log_level, **websocket_options(settings),
    )
    return 0


# Clients send the websocket little (an auth message, pings): a megabyte frame is an attack.
WS_MAX_BYTES = 64 * 1024


def websocket_options(settings) -> dict:
    """uvicorn's websocket settings. Compression is off unless asked for: the same frame is
    compressed again for every client (permessage-deflate keeps a context per connection),
    which with 100 dashboards cost more CPU than locating the fixes."""
    return {"ws": "websockets-sansio", "ws_max_size": WS_MAX_BYTES,
            "ws_per_message_deflate": settings.stream_compression}


def cmd_locate(args: argparse.Namespace) -> int:
    """A locator process: partitions of the broker's log in, fixes out, until SIGTERM or Ctrl-C."""
    import asyncio
    import signal

    from app.services import Services

    settings = _settings(args).model_copy(update={"role": "locate"})
    if not settings.broker_url:
        raise CommandError("locus locate needs LOCUS_BROKER_URL=nats://host:4222 (the log it locates from)")
    _database(args).dispose()

    async def run() -> None:
        from app.middleware import install_log_filters

        install_log_filters()
        services = Services.create(settings)
        await services.start()
        print(f"Locus locator on {services.db.safe_url}, log {settings.broker_url} "
              f"({settings.partitions} partitions)", flush=True)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        try:
            await stop.wait()
        finally:
            await services.stop()

    asyncio.run(run())
    return 0


def _safe_url(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


# Imports and seeding are one transaction each, longer than a request may take.
LONG_WORK_S = 3600.0


def _seed(args, doc: dict, lines: list[dict]) -> None:
    from app.deployment.schemas import DeploymentDocument
    from app.deployment.service import import_document
    from app.survey import service as survey

    db = _database(args)
    with db.unit_of_work(timeout_s=LONG_WORK_S) as session:
        import_document(session, DeploymentDocument.model_validate(doc))
        summary = survey.summary(session, doc["site"]["id"])
        if lines and summary.wifi_fingerprints + summary.uwb_fingerprints == 0:
            survey.import_lines(session, doc["site"]["id"], lines)
    db.dispose()


def _wait_healthy(url: str, timeout_s: float = 30.0) -> bool:
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/api/v1/health", timeout=1.0).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    return False


def cmd_demo(args: argparse.Namespace) -> int:
    import numpy as np
    import uvicorn

    from app.main import create_app
    from app.simulation.live import run_simulation
    from app.simulation.scenarios import demo_deployment, demo_survey_lines

    if args.database_url is None and not os.environ.get("LOCUS_DATABASE_URL"):
        args.database_url = f"sqlite:///{Path.cwd() / DEMO_DB}"
    # The demo is for trying Locus on one's own machine: open, and it says so at start.
    settings = _settings(args).model_copy(update={"auth": "off"})
    doc = demo_deployment()
    # The flat surveyed as seed 000 describes (FAUL distance vectors) and a WiFi radio map.
    _seed(args, doc, demo_survey_lines(np.random.default_rng(7)))
    url = f"http://{settings.host}:{settings.port}"
    server = uvicorn.Server(uvicorn.Config(create_app(settings), host=settings.host, port=settings.port,
                                           log_level="warning", **websocket_options(settings)))
    stop = threading.Event()

    def simulate() -> None:
        if not _wait_healthy(url):
            log.error("the demo server did not come up on %s", url)
            return
        print(f"Locus demo: open {url}/  ({args.tags} simulated tags walking the demo flat; Ctrl-C stops)\n"
              f"  database: {_safe_url(settings.database_url)} (pass it to other commands: "
              f"--database-url {_safe_url(settings.database_url)})", flush=True)
        run_simulation(doc, url, n_tags=args.tags, rate_hz=args.rate_hz, stop_event=stop,
                       duration_s=args.duration_s, seed=int(time.time()))
        if args.duration_s is not None:
            server.should_exit = True

    thread = threading.Thread(target=simulate, name="locus-demo-sim", daemon=True)
    thread.start()
    try:
        server.run()
    finally:
        stop.set()
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from app.simulation.live import run_simulation

    doc = json.loads(Path(args.deployment).read_text())
    errors: list[str] = []

    def note(path, error) -> None:
        if len(errors) < 1:
            errors.append(f"{path}: HTTP {error.status_code}: {error.text[:200]}" if hasattr(error, "status_code")
                          else f"{path}: {error}")

    counts = run_simulation(doc, args.url, n_tags=args.tags, rate_hz=args.rate_hz, duration_s=args.duration_s,
                            seed=args.seed, put_deployment=args.put_deployment,
                            api_key=args.key or os.environ.get("LOCUS_API_KEY"), on_error=note)
    print(json.dumps(counts))
    if counts["posts_failed"]:
        print(f"locus simulate: {counts['posts_failed']} of {counts['posts_failed'] + counts['posts_ok']} posts "
              f"failed; the first: {errors[0] if errors else '?'}", file=sys.stderr)
        return 1
    return 0


DEMO_DB = "locus-demo.db"


def _database(args: argparse.Namespace):
    """The database the command names, migrated to head; an unreachable or missing one is a
    :class:`CommandError` (one line, exit 2)."""
    from sqlalchemy.exc import ArgumentError, DBAPIError, NoSuchModuleError

    from app.storage.db import Database, migrate_to_head

    url = _settings(args).database_url
    try:
        db = Database(url)
    except (ArgumentError, NoSuchModuleError, ValueError) as exc:
        raise CommandError(f"{url!r} is not a database URL Locus can use ({exc}); expected sqlite:///FILE, a file "
                           "path, or postgresql://user@host:5432/db") from None
    try:
        migrate_to_head(db.engine)
    except DBAPIError as exc:
        db.dispose()
        reason = str(exc.orig).strip().splitlines()[0] if exc.orig is not None else str(exc)
        raise CommandError(f"cannot use the database {db.safe_url}: {reason}") from None
    return db


class CommandError(Exception):
    """A failure the user can fix, told in one line (exit 2); --debug shows the traceback."""


def floorplan_files(path: Path, doc, settings) -> dict[str, tuple[str, bytes]]:
    """The floorplan images a deployment file names, read from beside it: floor id -> (media
    type, bytes). A name that leads out of the file's folder (``..``, an absolute path, a
    symbolic link pointing elsewhere) is refused; so is anything but a PNG, JPEG or WebP."""
    from app.deployment.floorplans import check_image
    from app.errors import LocusError

    folder = path.resolve().parent
    images = {}
    for i, floor in enumerate(doc.floors):
        image = floor.floorplan.image if floor.floorplan else None
        if not image:
            continue
        field = f"floors[{i}].floorplan.image"
        target = (folder / image).resolve()
        if not target.is_relative_to(folder):
            raise LocusError(f"{image!r} lies outside the deployment file's folder {folder}", field=field)
        if not target.is_file():
            continue  # a name only: the image can be uploaded later (PUT .../floorplan)
        data = target.read_bytes()
        images[floor.id] = (check_image(data, declared=None, max_bytes=settings.max_floorplan_bytes,
                                        max_pixels=settings.max_floorplan_pixels, field=field), data)
    return images


def cmd_deploy_import(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from app.deployment import repository
    from app.deployment.schemas import DeploymentDocument
    from app.deployment.service import import_document
    from app.deployment.validation import DeploymentLimits
    from app.errors import LocusError, validation_errors

    path = Path(args.file)
    settings = _settings(args)
    try:
        doc = DeploymentDocument.model_validate_json(path.read_bytes())
        images = floorplan_files(path, doc, settings)
    except ValidationError as exc:
        for error in validation_errors(exc.errors()):
            print(f"{path}: {error['field']}: {error['message']}", file=sys.stderr)
        return 2
    except LocusError as exc:
        for error in exc.errors or [{"field": exc.field or "", "message": exc.message}]:
            print(f"{path}: {error['field']}: {error['message']}", file=sys.stderr)
        return 2
    db = _database(args)
    try:
        with db.unit_of_work(timeout_s=LONG_WORK_S) as session:
            result = import_document(session, doc, limits=DeploymentLimits.from_settings(settings))
            for floor_id, (media, data) in images.items():
                repository.put_floorplan(session, doc.site.id, floor_id, media, data)
    except LocusError as exc:
        for error in exc.errors or [{"field": exc.field or "", "message": exc.message}]:
            print(f"{path}: {error['field']}: {error['message']}", file=sys.stderr)
        return 2
    print(result.model_dump_json())
    return 0


def cmd_deploy_export(args: argparse.Namespace) -> int:
    from app.deployment.service import export_document
    from app.errors import LocusError

    db = _database(args)
    try:
        with db.unit_of_work() as session:
            doc = export_document(session, args.site_id).dump()
    except LocusError as exc:
        hint = ""
        if exc.status == 404 and (Path.cwd() / DEMO_DB).exists() and DEMO_DB not in db.url:
            hint = f" (the demo's database is ./{DEMO_DB}: add --database-url sqlite:///{Path.cwd() / DEMO_DB})"
        print(f"locus deploy export: {exc.to_dict()['detail']} in {db.safe_url}{hint}", file=sys.stderr)
        return 2
    text = json.dumps(doc, indent=2)
    if args.output:
        Path(args.output).write_text(text + "\n")
    else:
        print(text)
    return 0


def cmd_auth_create_key(args: argparse.Namespace) -> int:
    """Print the new key's secret alone on stdout, once (only its hash is stored)."""
    from pydantic import TypeAdapter, ValidationError

    from app.auth import service
    from app.auth.schemas import KeyCreate
    from app.errors import LocusError, validation_errors

    try:
        request = TypeAdapter(KeyCreate).validate_python({"name": args.name, "scope": args.scope, "site_id": args.site})
    except ValidationError as exc:
        for error in validation_errors(exc.errors()):
            print(f"locus auth create-key: {error['field']}: {error['message']}", file=sys.stderr)
        return 2
    db = _database(args)
    try:
        with db.unit_of_work() as session:
            created = service.create_key(session, name=request.name, scope=request.scope, site_id=request.site_id)
    except LocusError as exc:
        print(f"locus auth create-key: {exc.message}", file=sys.stderr)
        return 2
    finally:
        db.dispose()
    print(created.secret)
    return 0


def cmd_auth_list(args: argparse.Namespace) -> int:
    from app.auth import service

    db = _database(args)
    with db.unit_of_work() as session:
        keys = service.list_keys(session)
    db.dispose()
    if args.json:
        print(json.dumps([k.model_dump(mode="json") for k in keys], indent=2))
        return 0
    def when(moment) -> str:
        return moment.strftime("%Y-%m-%d %H:%M") if moment else "-"

    rows = [("NAME", "SCOPE", "SITE", "PREFIX", "CREATED", "LAST USED", "REVOKED")]
    for k in keys:
        rows.append((k.name, k.scope, k.site_id or "*", k.prefix + "...", when(k.created_at), when(k.last_used_at),
                     when(k.revoked_at)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
    return 0


def cmd_auth_revoke(args: argparse.Namespace) -> int:
    from app.auth import service
    from app.errors import LocusError

    db = _database(args)
    try:
        with db.unit_of_work() as session:
            service.revoke_key(session, args.name)
    except LocusError as exc:
        print(f"locus auth revoke: {exc.message}", file=sys.stderr)
        return 2
    finally:
        db.dispose()
    print(f"revoked {args.name} (other running workers stop accepting it within LOCUS_KEY_CACHE_S)", file=sys.stderr)
    return 0


def cmd_model_train_nlos(args: argparse.Namespace) -> int:
    from app.training.nlos import main as train_main

    argv = ["--data", args.data] + (["--out", args.out] if args.out else []) + (["--no-svm"] if args.no_svm else [])
    return train_main(argv)


def cmd_model_status(args: argparse.Namespace) -> int:
    """A site's survey models as the server reports them (GET /api/v1/sites/{id}/models);
    with --wait, until they are no longer training."""
    import httpx

    url = f"{args.url.rstrip('/')}/api/v1/sites/{args.site_id}/models"
    key = args.key or os.environ.get("LOCUS_API_KEY")
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    deadline = time.monotonic() + (args.wait or 0.0)
    while True:
        try:
            r = httpx.get(url, timeout=10, headers=headers)
        except httpx.HTTPError as exc:
            print(f"locus model status: {exc}", file=sys.stderr)
            return 2
        if r.status_code != 200:
            print(f"locus model status: {r.json().get('detail', r.text)}", file=sys.stderr)
            return 2
        status = r.json()
        if status["status"] != "training" or time.monotonic() >= deadline:
            break
        time.sleep(0.2)
    if args.json:
        print(json.dumps(status))
    else:
        lines = status["survey_lines"]
        rows = [("site", status["site_id"]), ("status", status["status"]),
                ("site version", f"{status['site_version']} (models trained on {status['serving_version']})"),
                ("fitted at", status["fitted_at"] or "-"),
                ("survey lines", f"{lines['wifi']} wifi, {lines['uwb']} uwb"),
                ("methods", ", ".join(status["methods"]) or "-")]
        if status["reason"]:
            rows.append(("reason", status["reason"]))
        width = max(len(k) for k, _ in rows)
        print("\n".join(f"{k:<{width}}  {v}" for k, v in rows))
    return 1 if status["status"] == "failed" else 0


def cmd_eval(args: argparse.Namespace) -> int:
    from app.evaluation.cli import run_eval

    return run_eval(args)


def cmd_dataset_convert(args: argparse.Namespace) -> int:
    from app.datasets import convert
    from app.evaluation.progress import ProgressBar

    bar = ProgressBar(f"convert {args.name}")
    try:
        summary = convert(args.name, Path(args.src), Path(args.out_dir), progress=bar.update)
    except ValueError as exc:
        bar.close()
        print(f"locus dataset convert: {exc}", file=sys.stderr)
        return 2
    bar.close()
    print(json.dumps(summary, indent=2, default=str))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from app.calibration.cli import add_commands as add_anchor_commands
    from app.survey.cli import add_commands as add_survey_commands
    from app.status.cli import add_commands as add_status_commands
    from app.training.cli import add_version_commands as add_model_version_commands
    from app.config import NLOS_CLASSIFIERS

    parser = argparse.ArgumentParser(prog="locus", description=__doc__)
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")
    sub = parser.add_subparsers(dest="command", required=True)

    def server_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--host", default=None)
        p.add_argument("--port", type=int, default=None)
        p.add_argument("--database-url", default=None, help="default: LOCUS_DATABASE_URL or a SQLite file here")

    serve = sub.add_parser("serve", help="run the server")
    server_options(serve)
    serve.add_argument("--workers", type=int, default=None)
    serve.add_argument("--role", choices=("all", "ingest"), default=None,
                       help="all: take reports and locate them (default); ingest: take reports only, for "
                            "`locus locate` processes to locate (needs LOCUS_BROKER_URL)")
    serve.set_defaults(func=cmd_serve)

    locate = sub.add_parser("locate", help="locate reports from the broker's log, serving no HTTP "
                                           "(needs LOCUS_BROKER_URL)")
    locate.add_argument("--database-url", default=None)
    locate.set_defaults(func=cmd_locate)

    demo = sub.add_parser("demo", help="the server with a seeded demo flat and simulated tags")
    server_options(demo)
    demo.add_argument("--tags", type=int, default=3)
    demo.add_argument("--rate-hz", type=float, default=5.0)
    demo.add_argument("--duration-s", type=float, default=None, help="stop after this long (default: run until Ctrl-C)")
    demo.set_defaults(func=cmd_demo)

    simulate = sub.add_parser("simulate", help="walk simulated tags and post their reports to a server")
    simulate.add_argument("--deployment", required=True)
    simulate.add_argument("--url", required=True)
    simulate.add_argument("--tags", type=int, default=3)
    simulate.add_argument("--rate-hz", type=float, default=5.0)
    simulate.add_argument("--duration-s", type=float, default=None)
    simulate.add_argument("--seed", type=int, default=0)
    simulate.add_argument("--put-deployment", action="store_true", help="PUT the deployment to the server first")
    simulate.add_argument("--key", default=None, help="API key to post with (default: LOCUS_API_KEY)")
    simulate.set_defaults(func=cmd_simulate)

    deploy = sub.add_parser("deploy", help="import or export a deployment file").add_subparsers(dest="action", required=True)
    imp = deploy.add_parser("import")
    imp.add_argument("file")
    imp.add_argument("--database-url", default=None)
    imp.set_defaults(func=cmd_deploy_import)
    exp = deploy.add_parser("export")
    exp.add_argument("site_id")
    exp.add_argument("-o", "--output", default=None)
    exp.add_argument("--database-url", default=None)
    exp.set_defaults(func=cmd_deploy_export)

    auth = sub.add_parser("auth", help="API keys (CONTRACT §7)").add_subparsers(dest="action", required=True)
    create = auth.add_parser("create-key", help="make a key and print its secret (once)")
    create.add_argument("--name", required=True)
    create.add_argument("--scope", required=True, choices=("ingest", "read", "admin"))
    create.add_argument("--site", default=None, help="the one site the key works on (default: every site)")
    create.add_argument("--database-url", default=None)
    create.set_defaults(func=cmd_auth_create_key)
    listing = auth.add_parser("list", help="every key (never the secrets)")
    listing.add_argument("--json", action="store_true")
    listing.add_argument("--database-url", default=None)
    listing.set_defaults(func=cmd_auth_list)
    revoke = auth.add_parser("revoke", help="revoke a key by name")
    revoke.add_argument("name")
    revoke.add_argument("--database-url", default=None)
    revoke.set_defaults(func=cmd_auth_revoke)

    ev = sub.add_parser("eval", help="replay a test file through the pipeline and score it")
    ev.add_argument("--deployment", required=True)
    ev.add_argument("--train", default=None)
    ev.add_argument("--test", required=True)
    ev.add_argument("--method", default="auto")
    ev.add_argument("--nlos-classifier", choices=NLOS_CLASSIFIERS, default=None,
                    help="how ranges are judged LOS/NLOS (default: LOCUS_NLOS_CLASSIFIER, else rule)")
    ev.add_argument("--json", action="store_true")
    ev.add_argument("--report", default=None, help="directory for the CDF plot and per-fix CSV")
    ev.set_defaults(func=cmd_eval)

    model = sub.add_parser("model", help="learned models").add_subparsers(dest="action", required=True)
    nlos = model.add_parser("train-nlos", help="train the LOS/NLOS diagnostics model on labelled ranges")
    nlos.add_argument("--data", required=True, help="uwb-kolakowski-2018 ranges.csv (or a file like it)")
    nlos.add_argument("--out", default=None, help="write the parameters JSON here (the shipped one: "
                      "app/estimation/data/nlos_diagnostics.json)")
    nlos.add_argument("--no-svm", action="store_true", help="skip the RBF-SVM comparison")
    nlos.set_defaults(func=cmd_model_train_nlos)
    status = model.add_parser("status", help="a site's survey models on a server: training, ready or failed")
    status.add_argument("--key", default=None, help="a read key (default: LOCUS_API_KEY)")
    status.add_argument("site_id")
    status.add_argument("--url", default="http://127.0.0.1:8000", help="the server (default: %(default)s)")
    status.add_argument("--wait", type=float, default=None, metavar="S", help="wait up to S seconds while training")
    status.add_argument("--json", action="store_true")
    status.set_defaults(func=cmd_model_status)
    add_model_version_commands(model)

    ds = sub.add_parser("dataset", help="real data sets").add_subparsers(dest="action", required=True)
    conv = ds.add_parser("convert", help="write deployment.json, train.jsonl and test.jsonl")
    conv.add_argument("name")
    conv.add_argument("src")
    conv.add_argument("out_dir")
    conv.set_defaults(func=cmd_dataset_convert)
    add_anchor_commands(sub)
    add_survey_commands(sub)
    add_status_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = logging.DEBUG if args.debug else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per simulated POST is noise
    if not args.debug:
        logging.getLogger("alembic").setLevel(logging.WARNING)  # seven lines per command said nothing
    try:
        return args.func(args)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        if args.debug:
            raise
        print(f"locus {args.command}: {_one_line(exc)}", file=sys.stderr)
        return 2


def _one_line(exc: Exception) -> str:
    """What went wrong, without a traceback (``--debug`` shows it)."""
    from pydantic import ValidationError

    from app.errors import LocusError

    if isinstance(exc, CommandError):
        return str(exc)
    if isinstance(exc, FileNotFoundError):
        return f"{exc.filename}: no such file"
    if isinstance(exc, (IsADirectoryError, PermissionError)):
        return f"{exc.filename}: {exc.strerror}"
    if isinstance(exc, json.JSONDecodeError):
        return f"not valid JSON: {exc}"
    if isinstance(exc, LocusError):
        return exc.to_dict()["detail"]
    if isinstance(exc, ValidationError):
        return "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()[:5])
    return f"{type(exc).__name__}: {exc} (run with --debug for the traceback)"


if __name__ == "__main__":
    sys.exit(main())
