"""Everything the app does, as plain functions: the pages only lay out widgets and call these.

Every rule the app enforces lives here (who may do what, what a valid submission is, which
object comes next, what a ban excludes), so the tests check each without a browser. Nothing here
imports Streamlit. One module per page concern:

* `common`: the store handle, form tokens, the snapshot cache (and the concurrency story);
* `signin`: annotator and curator sign-in, the curator guard;
* `annotation`: the next object, validating and storing one response (Annotate page);
* `queueing`: the queue's policy and gold rate (their one configuration), the active policy's
  model scores (Annotate page);
* `media`: turntable GIFs and the decimated 3D view (every page that shows an object);
* `curation`: the curator's queue, decisions, decision log, snapshots and gold items (Curate page);
* `auditing`: agreement, distributions, annotator quality and gold accuracy, bans (Audit page);
* `baseline`: the human retrieval baseline's trials and table (Human baseline page);
* `results`: published result tables and run reports (Results page);
* `console`: the read-only SQL box (Results page);
* `grounding`: runs, models and candidates of the Ground page.

Pages import the module they need (`from app.services import annotation`); the names below are
re-exported so `from app import services; services.next_object(...)` keeps working.
"""
from __future__ import annotations

from app.appstore import AppStore
from app.services.annotation import (DESCRIPTION_GUIDE, MAX_CHARS, MIN_CHARS, MIN_WORDS,
                                     NEXT_OBJECT_SQL, TARGET_RATINGS, Assignment, SubmitResult,
                                     annotation_progress, clean_description, next_object,
                                     submit_annotation, validate_annotation)
from app.services.auditing import audit, ban, live_ratings
from app.services.baseline import (BASELINE_SPLITS, Trial, TrialResult, baseline_table,
                                   baseline_trials, candidate_turntables, next_trial, submit_trial)
from app.services.common import TOKEN_RE, load_snapshot, new_token, open_store
from app.services.console import run_query
from app.services.curation import (FLAG_FILTERS, STATUSES, check_names, create_snapshot,
                                   curation_queue, decide, decision_log, object_checks,
                                   snapshot_versions)
from app.services.grounding import (NO_RUN, cached_grounder, depth_preview, grounding_runs,
                                    load_grounder, object_depth, read_depth_upload, run_classes,
                                    split_objects)
from app.services.media import MAX_VIEW_FACES, decimate, gif_bytes, mesh_figure, turntable, view_mesh
from app.services.results import report_parts, results_table, run_reports
from app.services.signin import Principal, SignInError, check_curator, sign_in_annotator, sign_in_curator

__all__ = [
    "AppStore", "Principal", "SignInError", "open_store", "new_token", "TOKEN_RE", "load_snapshot",
    "sign_in_annotator", "sign_in_curator", "check_curator",
    "TARGET_RATINGS", "MIN_CHARS", "MIN_WORDS", "MAX_CHARS", "DESCRIPTION_GUIDE", "NEXT_OBJECT_SQL",
    "Assignment", "SubmitResult", "next_object", "clean_description", "validate_annotation",
    "submit_annotation", "annotation_progress",
    "MAX_VIEW_FACES", "turntable", "gif_bytes", "decimate", "view_mesh", "mesh_figure",
    "FLAG_FILTERS", "STATUSES", "check_names", "curation_queue", "object_checks", "decide",
    "decision_log", "create_snapshot", "snapshot_versions",
    "live_ratings", "audit", "ban",
    "BASELINE_SPLITS", "Trial", "TrialResult", "baseline_trials", "next_trial",
    "candidate_turntables", "submit_trial", "baseline_table",
    "results_table", "run_reports", "report_parts", "run_query",
    "NO_RUN", "grounding_runs", "load_grounder", "run_classes", "cached_grounder", "split_objects",
    "object_depth", "read_depth_upload", "depth_preview",
]
