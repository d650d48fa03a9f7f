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
    for name in ("database_url", "host", "port", "workers"):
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
    _export_env(settings)
    if settings.workers > 1 and settings.database_url.startswith("sqlite"):
        log.warning("several workers on SQLite serialise their writes; PostgreSQL scales better")
    if settings.workers > 1 and not settings.redis_url:
        log.warning("several workers without LOCUS_REDIS_URL: a websocket sees only its own worker's fixes")
    print(f"Locus on http://{settings.host}:{settings.port}/  (database: {_safe_url(settings.database_url)})", flush=True)
    uvicorn.run(
        "app.main:create_app", factory=True, host=settings.host, port=settings.port,
        workers=settings.workers, log_level=settings.log_level, ws="websockets-sansio",
    )
    return 0


def _safe_url(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def _seed(settings, doc: dict, lines: list[dict]) -> None:
    from app.deployment.schemas import DeploymentDocument
    from app.deployment.service import import_document
    from app.storage.db import Database, migrate_to_head
    from app.survey import service as survey

    db = Database(settings.database_url)
    migrate_to_head(db.engine)
    with db.unit_of_work() as session:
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
        args.database_url = f"sqlite:///{Path.cwd() / 'locus-demo.db'}"
    settings = _settings(args)
    doc = demo_deployment()
    # The flat surveyed as seed 000 describes (FAUL distance vectors) and a WiFi radio map.
    _seed(settings, doc, demo_survey_lines(np.random.default_rng(7)))
    url = f"http://{settings.host}:{settings.port}"
    server = uvicorn.Server(uvicorn.Config(create_app(settings), host=settings.host, port=settings.port,
                                           log_level="warning", ws="websockets-sansio"))
    stop = threading.Event()

    def simulate() -> None:
        if not _wait_healthy(url):
            log.error("the demo server did not come up on %s", url)
            return
        print(f"Locus demo: open {url}/  ({args.tags} simulated tags walking the demo flat; Ctrl-C stops)", flush=True)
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
    counts = run_simulation(doc, args.url, n_tags=args.tags, rate_hz=args.rate_hz, duration_s=args.duration_s,
                            seed=args.seed, put_deployment=args.put_deployment)
    print(json.dumps(counts))
    return 0


def _database(args: argparse.Namespace):
    from app.storage.db import Database, migrate_to_head

    db = Database(_settings(args).database_url)
    migrate_to_head(db.engine)
    return db


def cmd_deploy_import(args: argparse.Namespace) -> int:
    import mimetypes

    from pydantic import ValidationError

    from app.deployment import repository
    from app.deployment.schemas import DeploymentDocument
    from app.deployment.service import import_document
    from app.errors import LocusError, validation_errors

    path = Path(args.file)
    try:
        doc = DeploymentDocument.model_validate_json(path.read_bytes())
    except ValidationError as exc:
        for error in validation_errors(exc.errors()):
            print(f"{path}: {error['field']}: {error['message']}", file=sys.stderr)
        return 2
    db = _database(args)
    try:
        with db.unit_of_work() as session:
            result = import_document(session, doc)
            for floor in doc.floors:
                image = floor.floorplan.image if floor.floorplan else None
                if image and (path.parent / image).is_file():
                    content_type = mimetypes.guess_type(image)[0] or "application/octet-stream"
                    repository.put_floorplan(session, doc.site.id, floor.id, content_type,
                                             (path.parent / image).read_bytes())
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
        print(exc.to_dict()["detail"], file=sys.stderr)
        return 2
    text = json.dumps(doc, indent=2)
    if args.output:
        Path(args.output).write_text(text + "\n")
    else:
        print(text)
    return 0


def cmd_fingerprints_import(args: argparse.Namespace) -> int:
    from app.errors import LocusError
    from app.jsonl import read_jsonl
    from app.survey import service

    from app.evaluation.progress import ProgressBar

    db = _database(args)
    try:
        lines = [line for line in read_jsonl(Path(args.file)) if line.get("kind") in service.SURVEY_KINDS]
        bar = ProgressBar(f"import {Path(args.file).name}")
        with db.unit_of_work() as session:
            summary = service.import_lines(session, args.site, lines,
                                           progress=lambda done: bar.update(done, len(lines)))
        bar.close()
    except LocusError as exc:
        print(exc.to_dict()["detail"], file=sys.stderr)
        return 2
    print(summary.model_dump_json())
    return 0


def cmd_model_train_nlos(args: argparse.Namespace) -> int:
    from app.training.nlos import main as train_main

    argv = ["--data", args.data] + (["--out", args.out] if args.out else []) + (["--no-svm"] if args.no_svm else [])
    return train_main(argv)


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
    from app.config import NLOS_CLASSIFIERS

    parser = argparse.ArgumentParser(prog="locus", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    def server_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--host", default=None)
        p.add_argument("--port", type=int, default=None)
        p.add_argument("--database-url", default=None, help="default: LOCUS_DATABASE_URL or a SQLite file here")

    serve = sub.add_parser("serve", help="run the server")
    server_options(serve)
    serve.add_argument("--workers", type=int, default=None)
    serve.set_defaults(func=cmd_serve)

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

    fp = sub.add_parser("fingerprints", help="survey data").add_subparsers(dest="action", required=True)
    fpi = fp.add_parser("import", help="wifi_fingerprint / uwb_fingerprint lines from a JSONL file")
    fpi.add_argument("file")
    fpi.add_argument("--site", required=True)
    fpi.add_argument("--database-url", default=None)
    fpi.set_defaults(func=cmd_fingerprints_import)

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

    ds = sub.add_parser("dataset", help="real data sets").add_subparsers(dest="action", required=True)
    conv = ds.add_parser("convert", help="write deployment.json, train.jsonl and test.jsonl")
    conv.add_argument("name")
    conv.add_argument("src")
    conv.add_argument("out_dir")
    conv.set_defaults(func=cmd_dataset_convert)
    add_anchor_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # one line per simulated POST is noise
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
