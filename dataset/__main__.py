"""`python -m dataset …`: the store's command line. Logic lives in the importable modules.

Each command imports what it uses when it runs, so `sql` or `snapshot list` never load the mesh
and rendering libraries (Open3D, trimesh), and `import-amt` works on a machine without them.

Exit codes (`dataset.core.errors`): 0 done; 1 an error after the work started (bad data found,
a job's items failed); 2 refused before any work, nothing written (a usage error, a bad name or
argument, a version that exists, `--strict`, SQL that would write); 3 imported, but some rows or
files were refused (listed in the report); 130 interrupted (Ctrl-C), 143 by SIGTERM: what was
committed is kept and rerunning the command resumes.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dataset.core.cli import (add_executor_arguments, command_parser, open_store, print_rows,
                              print_table, refusing, run_command)
from dataset.core.errors import EXIT_PARTIAL, EXIT_REFUSED, Refused


def _import_amt(args) -> int:
    from dataset.sources import amt as amt_import
    with refusing((FileNotFoundError,)):   # not a folder (missing, a FIFO, a file): nothing read
        amt_import.check_folder(Path(args.dir))
    store = open_store(args)
    try:
        report = amt_import.import_amt(args.dir, store, strict=args.strict)
    except amt_import.ImportRefused as exc:
        print(exc.report.summary(), file=sys.stderr)
        return EXIT_REFUSED
    print(report.summary())
    return EXIT_PARTIAL if report.bad_rows else 0


def _snapshot(args) -> int:
    store = open_store(args)
    if args.action == "list":
        from dataset.core.catalog import scan_versions
        manifests, broken = scan_versions(store)
        cols = ["version", "parent", "created_at", "objects", "responses", "tie_rule", "note"]
        print_rows(cols, [(m["version"], m.get("parent"), m["created_at"],
                           sum(m["counts"]["objects_by_class"].values()), m["counts"]["responses"],
                           m["rules"]["tie_rule"], m.get("note", "")) for m in manifests])
        for b in broken:
            print(f"warning: {b}", file=sys.stderr)
        return 0
    from dataset import snapshot
    _check_snapshot_names(store, args)
    if args.action == "create":
        m = snapshot.create(store, args.version, note=args.note, tie_rule=args.tie_rule,
                            seed=args.seed, parent=args.parent, class_name=args.class_name,
                            labels=args.labels)
        print(f"created snapshot {m['version']} (parent {m['parent']}): "
              f"{m['counts']['objects_by_class']}, {m['counts']['responses']} responses, "
              f"{m['blobs']['count']} blobs")
        if m["excluded"]:
            print(snapshot.excluded_summary(m["excluded"]))
        if m["agreement"]["not_computable"]:
            from dataset.snapshot.agreement import not_computable_summary
            print(not_computable_summary(m["agreement"]["not_computable"]))
    elif args.action == "show":
        print(json.dumps(snapshot.load(args.version, store).manifest, indent=2))
    elif args.action == "diff":
        print(json.dumps(snapshot.diff(store, args.version, args.other), indent=2))
    return 0


def _check_snapshot_names(store, args) -> None:
    """The versions a snapshot command names, checked before any work: a name that is not one,
    a new version that is taken (or differs from one only in case), a parent or a version to
    show or diff that is not there. Each is refused (exit 2); nothing has been written."""
    from dataset.core.catalog import (check_new_version_name, check_version_name, list_versions,
                                      version_folders)
    from dataset.core.cli import refusing
    from dataset.core.errors import Refused
    with refusing():
        names = [args.version] + ([args.other] if args.action == "diff" else [])
        if args.action == "create":
            check_new_version_name(args.version, version_folders(store))
            names = [args.parent] if args.parent is not None else []
        for name in names:
            check_version_name(name)
        have = [m["version"] for m in list_versions(store)]
        if args.action == "create" and (args.version in have
                                        or (store.snapshots_dir / args.version).exists()):
            raise Refused(f"snapshot {args.version!r} already exists in {store.snapshots_dir}; "
                          f"versions are immutable — choose a new name")
        for name in names:
            if not (store.snapshots_dir / name).is_dir():
                raise Refused(f"snapshot {name!r} not found in {store.snapshots_dir}; "
                              f"available: {have or 'none'}")


def _import_meshes(args) -> int:
    from dataset.core.executor import make_executor
    from dataset.sources.meshes import import_meshes
    store = open_store(args)
    report = import_meshes(store, args.path, args.layout, args.class_name,
                           max_bytes=int(args.max_mb * 2**20),
                           executor=make_executor(args.executor, args.workers, args.ray_address),
                           up=args.up, front=args.front)
    print(report.summary())
    return EXIT_PARTIAL if report.errors else 0


def _curate(args) -> int:
    from dataset.curation import decisions as curate_cli
    store = open_store(args)
    if args.accept or args.reject:
        ids = args.accept or args.reject
        status = "accepted" if args.accept else "rejected"
        n = curate_cli.decide(store, ids, status, args.curator, args.reason)
        print(f"{status} {n} objects as {args.curator}")
        return 0
    params = [args.class_name] if args.class_name else []
    if args.list == "flagged":
        cls = "AND o.class = ?" if args.class_name else ""
        print_rows(*store.rows(curate_cli.LIST_SQL.format(cls=cls), params))
    else:
        cls = "WHERE class = ?" if args.class_name else ""
        print_rows(*store.rows(f"SELECT class, status, count(*) AS objects FROM objects {cls} "
                               f"GROUP BY ALL ORDER BY ALL", params))
    return 0


def _process(args) -> int:
    """voxelize / render: resumable jobs over every stored mesh lacking that output."""
    from dataset.curation import jobs
    from dataset.core import plan
    from dataset.core.executor import make_executor
    store = open_store(args)
    cfg = jobs.RenderConfig(n_views=args.views, width=args.size, height=args.size,
                            roll_jitter_deg=args.roll, seed=args.seed) \
        if args.command == "render" else None
    if plan.announce(_job_plan(store, args, cfg), args.dry_run):
        return 0
    ex = make_executor(args.executor, args.workers, args.ray_address)
    if args.command == "voxelize":
        stats = jobs.voxelize_all(store, args.resolution, ex, args.class_name)
    else:
        stats = jobs.render_all(store, cfg, ex, args.class_name)
        if args.turntable:
            shaded = jobs.render_shaded_all(store, jobs.ShadedConfig(k=args.turntable), ex,
                                            args.class_name)
            stats["errors"] += shaded["errors"]
    print(f"{args.command}: {stats['done']} of {stats['todo']} objects done, "
          f"{len(stats['errors'])} errors")
    return _report_errors(stats["errors"])


def _job_plan(store, args, cfg):
    """The plan `voxelize` or `render` prints before it starts (``dataset.core.plan``)."""
    from dataset.curation import jobs
    from dataset.core import plan
    with plan.peek(store) as con:
        n = plan.query(con, "SELECT count(*) FROM objects WHERE mesh_checksum IS NOT NULL AND "
                            "status <> 'rejected'" + (" AND class = ?" if args.class_name else ""),
                       [args.class_name] if args.class_name else [])
        if args.command == "voxelize":
            steps = [jobs.plan_voxelize(store, con, args.resolution, args.class_name,
                                        args.workers)]
        else:
            steps = [jobs.plan_render(store, con, cfg, args.class_name, args.workers)]
            if args.turntable:
                steps.append(jobs.plan_shaded(store, con, jobs.ShadedConfig(k=args.turntable),
                                              args.class_name, args.workers))
    return plan.Plan(args.command + (f" --class {args.class_name}" if args.class_name else ""),
                     store.root, n[0][0] if n else 0, tuple(steps),
                     "wall times measured with 2 workers on this 2-core machine at load 4-6, "
                     "scaled by workers/2 up to the cores; a busier machine takes up to twice "
                     "as long; dataset/curation/jobs.py")


def _report_errors(errors: list[tuple[str, str]], limit: int | None = None) -> int:
    """Print per-item failures of a job; the exit code says whether there were any."""
    for key, err in errors[:limit]:
        print(f"  {key}: {err}")
    return 1 if errors else 0


def _build_demo(args) -> int:
    from dataset.demo import build_demo, plan_demo
    from dataset.core import plan
    from dataset.core.executor import make_executor
    store = open_store(args)
    classes = args.classes.split(",") if args.classes is not None else None
    if plan.announce(plan_demo(store, args.preset, args.workers, classes=classes), args.dry_run):
        return 0
    result = build_demo(store, args.preset,
                        make_executor(args.executor, args.workers, args.ray_address),
                        classes=classes)
    which = f", {args.classes}" if classes else ""
    print(f"build-demo ({args.preset}{which}): {result['total_seconds']}s "
          f"({', '.join(f'{k} {v}s' for k, v in result['seconds'].items())}); "
          f"{result['new_responses']} new responses; {len(result['errors'])} errors")
    return _report_errors(result["errors"])


def _build_amt_proxy(args) -> int:
    from dataset.demo import build_amt_proxy
    from dataset.core.executor import make_executor
    result = build_amt_proxy(open_store(args), args.dir,
                             make_executor(args.executor, args.workers, args.ray_address),
                             strict=args.strict)
    print(result["import"].summary())
    print(f"build-amt-proxy: {result['total_seconds']}s "
          f"({', '.join(f'{k} {v}s' for k, v in result['seconds'].items())}); "
          f"{result['proxies']} new proxy meshes; {len(result['errors'])} errors; "
          f"snapshot amt-proxy-v1")
    return _report_errors(result["errors"], limit=20) or (
        EXIT_PARTIAL if result["import"].bad_rows else 0)


def _gallery(args) -> int:
    from dataset.curation.gallery import gallery
    print(gallery(open_store(args), args.class_name, args.n, args.out))
    return 0


def _sql(args) -> int:
    import duckdb

    from dataset.core import progress
    from dataset.snapshot import sql
    store = open_store(args)
    notes: list[str] = []
    try:
        columns, rows = sql.query(store, args.query, notes,
                                  sql.limits("cli", args.timeout, args.memory_limit))
    except sql.WriteRefused as exc:
        print(exc, file=sys.stderr)
        return EXIT_REFUSED
    except duckdb.Error as exc:
        if progress.stop_requested():
            raise  # Ctrl-C cut the query short: main reports the interruption
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        for note in notes:
            print(f"note: {note}", file=sys.stderr)
    print_rows(columns, rows, "csv" if args.csv else "json" if args.json else "table")
    return 0


def _gc(args) -> int:
    """`gc`: list the blobs no live table or snapshot references; `--delete` removes them."""
    from dataset.snapshot import gc
    min_age = gc.MIN_AGE_S if args.min_age is None else args.min_age
    found = gc.collect(open_store(args), delete=args.delete, min_age=min_age,
                       log=lambda m: print(m, file=sys.stderr))
    for digest, size in found.orphans:
        print(f"{digest} {size}")
    verb = "deleted" if args.delete else "unreferenced (run with --delete to remove them)"
    print(f"{len(found.orphans)} blobs, {found.orphan_bytes} bytes {verb}; {found.referenced} "
          f"referenced blobs kept; {found.young} unreferenced blobs younger than {min_age:g} s "
          f"kept (a job may still be writing their rows)")
    return 0


def _curator(args) -> int:
    """`curator add NAME`: a curator with a password (prompted, or one line of stdin);
    `curator list`; `curator unlock NAME`: forget the failed sign-ins counted against NAME;
    `curator verify-code CODE`: whether a worker's completion code is one the app issued."""
    from dataset.core import accounts
    store = open_store(args)
    if args.action == "list":
        print_table(accounts.list_curators(store))
        return 0
    if not args.name:
        print(f"error: curator {args.action} needs a "
              f"{'CODE' if args.action == 'verify-code' else 'NAME'}", file=sys.stderr)
        return 2
    if args.action == "verify-code":   # a worker's completion code (the Annotate page's)
        from dataset.core.completion import verify_code
        got = verify_code(store.root, args.name)   # CodeRefused (exit 2) when it does not verify
        print(f"verified: worker {got.worker} reached the target of {got.target} responses in "
              f"session {got.session_id}")
        return 0
    if args.action == "unlock":
        try:   # a bad name, or no such curator: refused before anything changes
            with refusing((ValueError,)):
                n = accounts.unlock_curator(store, args.name)
        except KeyError as exc:   # its message, not its repr
            raise Refused(str(exc.args[0]) if exc.args else str(exc)) from None
        print(f"curator {args.name}: {n} failed sign-in(s) forgotten; the next attempt is "
              f"checked at once")
        return 0
    if args.password_stdin:
        password = sys.stdin.readline().rstrip("\r\n")
    else:
        import getpass
        password = getpass.getpass(f"password for curator {args.name}: ")
        if getpass.getpass("repeat it: ") != password:
            print("error: the two passwords differ; nothing stored", file=sys.stderr)
            return EXIT_REFUSED
    with refusing((ValueError,)):   # a bad name or password, a name taken: nothing stored
        accounts.add_curator(store, args.name, password, replace=args.replace)
    print(f"curator {args.name} {'has a new password' if args.replace else 'added'}")
    return 0


def _agreement(args) -> int:
    from dataset.core.schema import get_class
    from dataset.snapshot.agreement import compute_and_store  # reads the store, computes with annotation
    if args.class_name:
        try:
            get_class(args.class_name)
        except KeyError as exc:   # a class that does not exist: refused before any work
            raise Refused(str(exc).strip("'\"")) from None
    table = compute_and_store(open_store(args), args.class_name)
    if table.empty:
        print("no ratings in the store yet (import some with `python -m dataset import-amt DIR`)")
        return 0
    print_table(table, "csv" if args.csv else "table")
    return 0


def _move_live(args) -> int:
    """`move-live`: the app's answers from STORE/live.sqlite into store.duckdb (issue 38)."""
    from dataset.core.mover import move
    if args.batch < 1:
        raise Refused(f"--batch must be at least 1, got {args.batch}")
    print(move(open_store(args), batch=args.batch))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = command_parser("python -m dataset", __doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("import-amt", help="import AMT-format annotation CSVs from a folder")
    s.add_argument("dir")
    s.add_argument("--strict", action="store_true", help="refuse the whole import on any bad row")
    s.set_defaults(func=_import_amt)

    s = sub.add_parser("move-live", help="move the app's answers from STORE/live.sqlite into "
                       "store.duckdb (the app and `snapshot create` also do it themselves)")
    s.add_argument("--batch", type=int, default=500, help="responses per transaction")
    s.set_defaults(func=_move_live)

    s = sub.add_parser("agreement", help="Krippendorff's alpha and rating statistics per attribute")
    s.add_argument("--class", dest="class_name", default=None)
    s.add_argument("--csv", action="store_true")
    s.set_defaults(func=_agreement)

    s = sub.add_parser("snapshot", help="create, list, show or diff immutable snapshots")
    s.add_argument("action", choices=["create", "list", "show", "diff"])
    s.add_argument("version", nargs="?")
    s.add_argument("other", nargs="?", help="second version for diff")
    s.add_argument("--note", default="")
    s.add_argument("--tie-rule", default="random", choices=["random", "drop"])
    s.add_argument("--seed", type=int, default=0, help="seed of the random tie rule and splits")
    s.add_argument("--parent", default=None, help="parent version (default: the newest)")
    s.add_argument("--class", dest="class_name", default=None, help="freeze one class only")
    s.add_argument("--labels", default="mean", choices=["mean", "model"],
                   help="binarize the plain mean rating, or the worker model's estimate (annotation.workers)")
    s.set_defaults(func=_snapshot)

    s = sub.add_parser("import-meshes", help="ingest ShapeNet folders or loose mesh files")
    s.add_argument("path")
    s.add_argument("--layout", choices=["shapenet", "files"], required=True)
    s.add_argument("--class", dest="class_name", default=None,
                   help="class of loose files (required for --layout files); filter for shapenet")
    s.add_argument("--max-mb", type=float, default=200.0, help="refuse larger files unread")
    s.add_argument("--up", default="+y", help="up axis of loose files (default +y)")
    s.add_argument("--front", default="-z", help="front axis of loose files (default -z)")
    add_executor_arguments(s)
    s.set_defaults(func=_import_meshes)

    s = sub.add_parser("curate", help="list automatic check results, accept or reject objects")
    s.add_argument("--list", choices=["flagged", "status"], default="status")
    s.add_argument("--class", dest="class_name", default=None)
    s.add_argument("--accept", nargs="+", metavar="OBJECT_ID")
    s.add_argument("--reject", nargs="+", metavar="OBJECT_ID")
    s.add_argument("--reason", default="")
    s.add_argument("--curator", default="cli-curator")
    s.set_defaults(func=_curate)

    s = sub.add_parser("voxelize", help="solid occupancy grids for stored meshes (resumable)")
    s.add_argument("--resolution", type=int, default=64)
    s.add_argument("--class", dest="class_name", default=None)
    s.add_argument("--dry-run", action="store_true",
                   help="print the plan (objects, images, disk, estimated time) and stop; "
                        "writes nothing")
    add_executor_arguments(s)
    s.set_defaults(func=_process)

    s = sub.add_parser("render", help="depth views and shaded turntables (resumable)")
    s.add_argument("--views", type=int, default=24, help="depth views per object")
    s.add_argument("--size", type=int, default=128, help="image width and height")
    s.add_argument("--roll", type=float, default=0.0, help="max random roll in degrees")
    s.add_argument("--turntable", type=int, default=12, help="shaded views (0: none)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--class", dest="class_name", default=None)
    s.add_argument("--dry-run", action="store_true",
                   help="print the plan (objects, images, disk, estimated time) and stop; "
                        "writes nothing")
    add_executor_arguments(s)
    s.set_defaults(func=_process)

    s = sub.add_parser("build-demo", help="the embedded default: procedural objects → demo-v1")
    s.add_argument("--preset", default="default",
                   help="tiny (seconds, for tests), default (the README's main job) or paper")
    s.add_argument("--classes", default=None, metavar="CLASS,...",
                   help="build only these classes of the preset (couch, car, airplane), e.g. "
                        "--preset paper --classes couch: the same objects the whole preset "
                        "builds for them")
    s.add_argument("--dry-run", action="store_true",
                   help="print the plan (objects, images, disk, estimated time) and stop; "
                        "writes nothing")
    add_executor_arguments(s)
    s.set_defaults(func=_build_demo)

    s = sub.add_parser("build-amt-proxy", help="real annotations paired with proxy shapes")
    s.add_argument("dir")
    s.add_argument("--strict", action="store_true")
    add_executor_arguments(s)
    s.set_defaults(func=_build_amt_proxy)

    s = sub.add_parser("gallery", help="PNG grid of shaded renders with attribute scores")
    s.add_argument("--class", dest="class_name", required=True)
    s.add_argument("--n", type=int, default=24)
    s.add_argument("--out", default=None, help="PNG path (default STORE/gallery/CLASS.png)")
    s.set_defaults(func=_gallery)

    s = sub.add_parser("curator", help="add a curator with a password (the app's curator "
                       "sign-in), list them, unlock one the sign-in throttle slows, "
                       "or verify a worker's completion code")
    s.add_argument("action", choices=["add", "list", "unlock", "verify-code"])
    s.add_argument("name", nargs="?", help="the curator's name (verify-code: the worker's "
                   "completion code)")
    s.add_argument("--password-stdin", action="store_true",
                   help="read the password from the first line of stdin instead of prompting")
    s.add_argument("--replace", action="store_true", help="set a new password for an existing one")
    s.set_defaults(func=_curator)

    s = sub.add_parser("gc", help="list blobs that no live table or snapshot references "
                                  "(--delete removes them)")
    s.add_argument("--delete", action="store_true", help="remove the unreferenced blobs listed")
    s.add_argument("--min-age", type=float, default=None, metavar="SECONDS",
                   help="keep unreferenced blobs younger than this (default 3600: a running "
                        "job writes its blobs before the rows that point at them)")
    s.set_defaults(func=_gc)

    s = sub.add_parser("sql", help="read-only SQL over the store and snapshots (v3.ratings)")
    s.add_argument("query")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--csv", action="store_true")
    g.add_argument("--json", action="store_true")
    s.add_argument("--timeout", type=float, default=None, metavar="SECONDS",
                   help="stop the query after this long (default $GBEO_SQL_TIMEOUT or 300)")
    s.add_argument("--memory-limit", default=None, metavar="SIZE",
                   help="DuckDB memory limit, e.g. 512MB (default $GBEO_SQL_MEMORY or 4GB)")
    s.set_defaults(func=_sql)
    return p


def main(argv: list[str] | None = None) -> int:
    return run_command(_main, argv, "dataset")


def _main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "snapshot":
        needs = {"create": 1, "show": 1, "diff": 2, "list": 0}[args.action]
        given = sum(x is not None for x in (args.version, args.other))
        if given != needs:
            parser.error(f"snapshot {args.action} takes {needs} version name(s)")
    if args.command == "build-demo":  # checked here, so that parsing never imports the generators
        from dataset.demo import PRESETS
        if args.preset not in PRESETS:
            parser.error(f"argument --preset: invalid choice: {args.preset!r} "
                         f"(choose from {', '.join(sorted(PRESETS))})")
        if args.classes is not None:
            from dataset.demo import restrict_classes
            try:
                restrict_classes(PRESETS[args.preset], args.classes.split(","))
            except Refused as e:
                parser.error(f"argument --classes: {e}")
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
