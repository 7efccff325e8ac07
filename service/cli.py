"""`heatskin`: skin files locally, or run and use the service."""

import argparse
import json
import os
import sys
import typing
from pathlib import Path
from typing import TYPE_CHECKING

from pydantic import ValidationError

from heatskin.progress import bar_line
from worker import registry
from worker.errors import HeatskinError, first_error
from worker.formats import result_suffix, skeleton_json
from worker.local import skin_files
from worker.params import SkinParams

if TYPE_CHECKING:
    from redis import Redis

    from heatskin.client import Client
    from heatskin.progress import ConsoleProgress
    from service.settings import Settings

GRACEFUL_SHUTDOWN_S = 5.0
"""How long a stopping `heatskin serve` lets open requests finish; a held status request or an
event stream is cut after that (clients ask again, or reconnect)."""


class ProgressBar:
    """One line on stderr per stage, redrawn in place."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet

    def __call__(self, stage: str, fraction: float) -> None:
        if self.quiet:
            return
        sys.stderr.write("\r" + bar_line(stage, fraction))
        if fraction >= 1:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _resources(path: Path) -> dict[str, bytes]:
    """URI -> bytes of the files a .gltf refers to (buffers, images), found by the rules the
    service applies: relative paths inside its folder only, a missing one named."""
    if path.suffix.lower() != ".gltf":
        return {}
    from heatskin.client import referenced_files  # here: httpx and starlette cost a .glb's run 0.1 s
    from service import uploads

    files = [(name, file.read_bytes()) for name, file in referenced_files(path)]
    return uploads.match_resources((path.name, path.read_bytes()), files)


def _params(args: argparse.Namespace) -> SkinParams:
    """SkinParams from the flags `_add_param_flags` made; unset flags keep the model's defaults."""
    given = {}
    for name, field in SkinParams.model_fields.items():
        text = getattr(args, name, None)
        if text is None:
            continue
        items = [item.strip() for item in text.split(",") if item.strip()]
        if typing.get_origin(field.annotation) is list:
            given[name] = items
        elif typing.get_origin(field.annotation) is dict:
            pairs = [item.partition("=") for item in items]
            if any(not sep for _, sep, _ in pairs):
                raise HeatskinError(f"--{name.replace('_', '-')} takes NAME=VALUE pairs, comma-separated; got {text!r}")
            given[name] = {key.strip(): value.strip() for key, _, value in pairs}
        else:
            given[name] = text
    return SkinParams(**given)


def cmd_skin(args: argparse.Namespace) -> int:
    params = _params(args)
    mesh_path = Path(args.input)
    suffix = Path(args.output).suffix if args.output else ""
    # A suffix that names no output format is passed on as asked, to be refused with the choices.
    fmt = args.format or registry.output_named_by(suffix) or suffix.lstrip(".").lower() or None
    skeleton = (Path(args.skeleton).name, Path(args.skeleton).read_bytes()) if args.skeleton else None
    outcome = skin_files(
        (mesh_path.name, mesh_path.read_bytes()),
        params,
        fmt,
        skeleton,
        _resources(mesh_path),
        ProgressBar(args.quiet),
    )
    written_as = result_suffix(mesh_path.name, outcome.fmt)
    output = Path(args.output) if args.output else mesh_path.with_name(f"{mesh_path.stem}.skinned.{written_as}")
    output.write_bytes(outcome.data)
    if args.report:
        Path(args.report).write_text(json.dumps(outcome.report, indent=2))
    if not args.quiet:
        for warning in outcome.report["warnings"]:
            print(f"warning: {warning}", file=sys.stderr)
        print(f"wrote {output} in {outcome.report['engine_seconds']:.2f} s", file=sys.stderr)
    return 0


def cmd_schema(args: argparse.Namespace) -> int:
    schema = skeleton_json.schema() if args.what == "skeleton" else SkinParams.model_json_schema()
    print(json.dumps(schema, indent=2))
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service import embedded
    from service.app import create_app
    from service.limits import header_timeout_protocol
    from service.settings import Settings

    settings = Settings()
    embedded_mode = settings.redis_url is None
    count = args.workers if args.workers is not None else (os.cpu_count() or 1) if embedded_mode else 0
    supervisor = embedded.Supervisor(settings, count)
    try:
        settings = supervisor.start()
        print(
            f"heatskin: http://{args.host}:{args.port} with {count} worker(s), data in {settings.data_dir}",
            file=sys.stderr,
        )
        uvicorn.run(
            create_app(settings),
            host=args.host,
            port=args.port,
            log_level="warning",
            http=header_timeout_protocol(settings.header_timeout_s),
            # held status requests and event streams would otherwise hold a Ctrl-C until their jobs end
            timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
        )
    finally:
        supervisor.close()
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    from service import queue
    from service.embedded import SupervisedWorker
    from service.settings import Settings
    from worker import jobs

    settings = Settings()
    jobs.preload(settings.store_url)
    redis = queue.connect(settings, retries=queue.WORKER_REDIS_RETRIES)
    worker = SupervisedWorker(
        queue.queues(redis),
        connection=redis,
        serializer=queue.JSONSerializer,
        job_monitoring_interval=5,
        worker_ttl=settings.worker_heartbeat_ttl_s,
    )
    worker.work(burst=args.burst, logging_level="WARNING")
    return 0


def _key_store(settings: "Settings") -> str:
    """Where keys of these settings live, said so that a wrong data dir is noticed; refuses a data
    dir that no server has used, whose keys no running server would see."""
    if settings.redis_url:
        return f"Redis {settings.redis_url}"
    data_dir = settings.data_dir.resolve()
    if not (data_dir / "redis").is_dir():
        unset = "HEATSKIN_DATA_DIR" not in os.environ
        source = "the default: HEATSKIN_DATA_DIR is not set" if unset else "from HEATSKIN_DATA_DIR"
        raise HeatskinError(
            f"no Heatskin data dir at {data_dir} ({source}): set HEATSKIN_DATA_DIR to the server's data dir "
            "(`heatskin serve` prints it at start), or HEATSKIN_REDIS_URL to its Redis"
        )
    return f"data dir {data_dir}"


def _redis_address(redis: "Redis") -> str:
    where = redis.connection_pool.connection_kwargs
    return f"unix://{where['path']}" if "path" in where else f"redis://{where.get('host')}:{where.get('port')}"


def cmd_keys(args: argparse.Namespace) -> int:
    from service import embedded, keys
    from service.settings import Settings

    settings = Settings()
    store = _key_store(settings)
    with embedded.connection(settings) as redis:
        where = f"{store} (Redis {_redis_address(redis)})" if not settings.redis_url else store
        if args.action == "add":
            if not args.name:
                raise HeatskinError("give the key a name: heatskin keys add NAME")
            print(keys.add(redis, args.name))
            print(f"key {args.name!r} added to {where}; keep it now: only its hash is stored", file=sys.stderr)
        elif args.action == "list":
            print("\n".join(keys.names(redis)))
            print(f"keys of {where}", file=sys.stderr)
        elif not keys.revoke(redis, args.name):
            raise HeatskinError(f"no key named {args.name!r} in {where}")
        else:
            print(f"key {args.name!r} revoked in {where}", file=sys.stderr)
    return 0


def _add_param_flags(parser: argparse.ArgumentParser) -> None:
    """A flag for every SkinParams field, so the CLI offers exactly what the API takes."""
    for name, field in SkinParams.model_fields.items():
        origin = typing.get_origin(field.annotation)
        options: dict[str, typing.Any] = {
            "help": f"{field.description} (default: {field.get_default(call_default_factory=True)!r})"
        }
        if origin is typing.Literal:
            options["choices"] = typing.get_args(field.annotation)
        elif origin is list:
            options |= {"metavar": "NAME,...", "help": "comma-separated; " + options["help"]}
        elif origin is dict:
            options |= {"metavar": "NAME=VALUE,...", "help": "comma-separated; " + options["help"]}
        parser.add_argument(f"--{name.replace('_', '-')}", **options)


def _resume_kind(client: "Client", given_id: str) -> str:
    """ "job" or "batch": what the id names on the server (a job is asked first)."""
    from heatskin.client import RequestFailed

    try:
        client.status(given_id)
        return "job"
    except RequestFailed as exc:
        if exc.status_code != 404:
            raise
    try:
        client.batch_status(given_id)
        return "batch"
    except RequestFailed as exc:
        if exc.status_code == 401:
            raise HeatskinError(f"no job with id {given_id!r} on {client.server}; a batch id needs --api-key") from exc
        if exc.status_code != 404:
            raise
    raise HeatskinError(f"no job or batch with id {given_id!r} on {client.server} (for this API key)")


def _submit_job(client: "Client", args: argparse.Namespace, console: "ConsoleProgress", job_id: str | None) -> Path:
    from heatskin.client import output_target

    target = args.output or (Path(args.input).resolve().parent if args.input else Path.cwd())
    output_target(target)
    if job_id is None:
        job_id = client.submit(args.input, args.skeleton, _params(args).model_dump(exclude_defaults=True))
        console.note(f"job {job_id} on {client.server} (follow it again with: heatskin submit --resume {job_id})")
    client.wait(job_id, console, args.timeout)
    return client.download(job_id, target, args.format)


def _submit_batch(client: "Client", args: argparse.Namespace, console: "ConsoleProgress", batch_id: str | None) -> Path:
    output = Path(args.output or (Path(args.input) if args.input else Path.cwd()) / "skinned")
    skipped = []
    if batch_id is None:
        batch_id, skipped = client.submit_batch(args.input, _params(args).model_dump(exclude_defaults=True))
        console.note(f"batch {batch_id} on {client.server} (follow it again with: heatskin submit --resume {batch_id})")
        for path in skipped:
            console.note(f"skipped {path.name}: not a model file")
    client.wait_batch(batch_id, console, args.timeout)
    return client.download_batch(batch_id, output, skipped).output


def cmd_submit(args: argparse.Namespace) -> int:
    from heatskin.client import Client, HeatskinClientError
    from heatskin.progress import ConsoleProgress

    if not args.input and not args.resume:
        raise HeatskinError("give a file (or a folder with --batch) to submit, or --resume ID")
    client = Client(args.server, args.api_key)
    console = ConsoleProgress(sys.stderr, args.quiet)
    try:
        kind = _resume_kind(client, args.resume) if args.resume else "batch" if args.batch else "job"
        if kind == "batch" and (args.format or args.skeleton):
            raise HeatskinError(
                "--format and --skeleton do not apply to a batch: it returns each file in its own kind "
                "and pairs a mesh with the skeleton file of the same name (knight.glb + knight.bvh)"
            )
        follow = _submit_batch if kind == "batch" else _submit_job
        written = follow(client, args, console, args.resume)
    except HeatskinClientError as exc:
        raise HeatskinError(str(exc)) from exc
    except KeyboardInterrupt as exc:
        raise HeatskinError("interrupted; the server goes on: follow it again with --resume and the id above") from exc
    finally:
        console.close()
    console.note(f"wrote {written}")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    from heatskin.client import Client, HeatskinClientError

    client = Client(args.server, args.api_key)
    try:
        kind = _resume_kind(client, args.id)
        state = client.status(args.id) if kind == "job" else client.batch_status(args.id)
    except HeatskinClientError as exc:
        raise HeatskinError(str(exc)) from exc
    print(json.dumps({"kind": kind} | state, indent=2))
    return 0


def _add_server_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", help="server URL (default: $HEATSKIN_SERVER or http://127.0.0.1:8000)")
    parser.add_argument("--api-key", help="API key (default: $HEATSKIN_API_KEY)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="heatskin", description="Automatic skin weights by volumetric heat diffusion."
    )
    commands = parser.add_subparsers(dest="command", required=True)

    skin = commands.add_parser("skin", help="skin a file on this machine, no server needed")
    skin.add_argument("input", help=f"mesh: {' '.join(registry.extensions_for('mesh'))}")
    skeletons = " ".join(registry.extensions_for("skeleton"))
    skin.add_argument("--skeleton", help=f"skeleton file for a mesh without one: {skeletons}")
    skin.add_argument("-o", "--output", help="output file (default: INPUT.skinned.<format>)")
    skin.add_argument(
        "--format", choices=registry.OUTPUT_NAMES, help="output format (default: from -o, else the input's kind)"
    )
    skin.add_argument("--report", help="write the JSON report here")
    skin.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    _add_param_flags(skin)
    skin.set_defaults(run=cmd_skin)

    submit = commands.add_parser("submit", help="skin a file (or a folder with --batch) on a Heatskin server")
    submit.add_argument("input", nargs="?", help="mesh file, or a folder with --batch (optional with --resume)")
    submit.add_argument("--skeleton", help="skeleton file for a mesh without one")
    _add_server_flags(submit)
    submit.add_argument(
        "-o", "--output", help="output file, or folder (an existing one or a name ending in /); default: by the input"
    )
    submit.add_argument("--format", choices=registry.OUTPUT_NAMES, help="result format (default: the input's kind)")
    submit.add_argument("--batch", action="store_true", help="send every model file of the folder as one batch")
    submit.add_argument("--resume", metavar="ID", help="follow and download a job or batch submitted before")
    submit.add_argument("--timeout", type=float, metavar="S", help="give up waiting after S seconds (the job goes on)")
    submit.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    _add_param_flags(submit)
    submit.set_defaults(run=cmd_submit)

    status = commands.add_parser("status", help="print a job's or batch's status on a Heatskin server as JSON")
    status.add_argument("id", help="the job or batch id that `heatskin submit` printed")
    _add_server_flags(status)
    status.set_defaults(run=cmd_status)

    serve = commands.add_parser(
        "serve", help="run the HTTP service (with a private Redis and workers when no REDIS_URL)"
    )
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--workers", type=int, help="worker processes (default: one per core when embedded, else 0)")
    serve.set_defaults(run=cmd_serve)

    worker = commands.add_parser("worker", help="run a worker on HEATSKIN_REDIS_URL's queues")
    worker.add_argument("--burst", action="store_true", help="exit when the queues are empty")
    worker.set_defaults(run=cmd_worker)

    keys_cmd = commands.add_parser("keys", help="manage API keys")
    keys_cmd.add_argument("action", choices=("add", "list", "revoke"))
    keys_cmd.add_argument("name", nargs="?", default="")
    keys_cmd.set_defaults(run=cmd_keys)

    schema = commands.add_parser("schema", help="print a JSON Schema: the skeleton format or the parameters")
    schema.add_argument("what", choices=("skeleton", "params"))
    schema.set_defaults(run=cmd_schema)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except HeatskinError as exc:
        print(f"heatskin: error: {exc.message}", file=sys.stderr)
    except ValidationError as exc:
        print(f"heatskin: error: {first_error(exc)}", file=sys.stderr)
    except OSError as exc:
        print(f"heatskin: error: {exc.strerror}: {exc.filename}", file=sys.stderr)
    return 2


def entry() -> None:
    """The `heatskin` command: main(), then exit without the interpreter's teardown.

    Every file is written and closed and every child process stopped by the time main()
    returns; unloading numpy and scipy would only add 0.08 s to a 0.9 s `heatskin skin`.
    """
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    entry()
