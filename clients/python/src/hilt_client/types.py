"""The API's JSON shapes (api/openapi.yaml), as typed dictionaries.

Answers are returned as the plain dictionaries the server sent; these types say which keys
they hold. ``total=False`` where the server may leave a key out.
"""

from __future__ import annotations

from typing import Any, Dict, List, Literal, Optional, TypedDict, Union

Scope = Literal["read", "write", "admin"]
JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
Algorithm = Literal["hvil", "bc-lstm", "bc-mlp", "hg-dagger-q"]
FeedbackKind = Literal[
    "full_inspection", "full_labels", "high_level_labels", "low_level_labels", "low_level_inspection"
]
#: A call-stack decision of an annotation: a callee's name, ``[name, arg]``, or ``None`` (return).
AnnotationDecision = Union[None, str, List[Union[str, int]]]


class TraceStep(TypedDict, total=False):
    observation: List[float]
    action: Optional[str]
    arg: int
    #: A continuous action's argument vector (``dim`` floats within its bounds).
    value: List[float]


class Trace(TypedDict, total=False):
    """One demonstration: steps whose last action is ``None`` (termination)."""

    steps: List[TraceStep]
    task: List[float]
    annotation: List[List[AnnotationDecision]]


class Dataset(TypedDict, total=False):
    id: int
    name: str
    observation_dim: int
    actions: List[Any]
    task_dim: int
    trace_count: int
    step_count: int
    annotated_count: int
    created_at: str
    preset: Optional[str]


class TraceSummary(TypedDict, total=False):
    id: int
    steps: int
    annotated: bool
    created_at: str


class Page(TypedDict):
    """A page of a listing; ``next_cursor`` is ``None`` on the last page."""

    items: List[Dict[str, Any]]
    next_cursor: Optional[str]


class Uploaded(TypedDict):
    inserted: int
    steps: int
    trace_ids: List[int]


class Progress(TypedDict, total=False):
    step: int
    total_steps: int
    loss: Optional[float]
    kl: Optional[float]
    validation_exact_match: Optional[float]
    best_validation_exact_match: Optional[float]
    traces_per_second: Optional[float]
    eta_seconds: Optional[float]


class Job(TypedDict, total=False):
    id: int
    dataset_id: int
    algorithm: str
    status: JobStatus
    progress: Progress
    policy_id: Optional[int]
    error: Optional[str]
    attempt: int
    max_attempts: int
    failed_attempts: int
    retry_at: Optional[str]
    resumed_from_step: Optional[int]
    checkpoint_step: Optional[int]
    attempts: List[Dict[str, Any]]
    cancel_requested: bool
    warm_start: Optional[Dict[str, int]]
    config: Dict[str, Any]
    hierarchy: Optional[Dict[str, Any]]
    created_at: str
    started_at: Optional[str]
    finished_at: Optional[str]
    heartbeat_at: Optional[str]


class Event(TypedDict):
    """One server-sent event of a job: ``history``, ``status``, ``progress`` or ``end``."""

    event: str
    data: Any
    id: Optional[str]


class Policy(TypedDict, total=False):
    id: int
    job_id: int
    dataset_id: int
    algorithm: str
    config: Dict[str, Any]
    train_config: Dict[str, Any]
    metrics: Dict[str, Any]
    weights_bytes: int
    created_at: str
    links: Dict[str, str]


class SessionCreated(TypedDict):
    id: str
    policy_id: int
    idle_timeout_seconds: int


class SessionInfo(TypedDict):
    id: str
    policy_id: int
    steps: int
    done: bool
    age_seconds: float
    idle_seconds: float


class StepAnswer(TypedDict, total=False):
    """The policy's action (``None``: it terminates), whether it is done, its call stack."""

    action: Optional[str]
    done: bool
    stack: List[str]
    arg: int
    #: A continuous action's argument vector.
    value: List[float]


class ActAnswer(StepAnswer, total=False):
    state: str
    #: The policy that took the step (through an alias: the one the episode started on).
    policy_id: int


class BatchResult(TypedDict, total=False):
    session_id: str
    ok: bool
    result: StepAnswer
    error: Dict[str, Any]


class Evaluation(TypedDict, total=False):
    policy_id: int
    traces: int
    exact_match: float
    per_step_accuracy: float
    structure_recovery: Optional[float]


class FeedbackLabel(TypedDict, total=False):
    step: int
    decision: int
    choice: Optional[str]
    arg: Optional[int]


class FeedbackCreated(TypedDict):
    id: int
    dataset_id: int
    session_id: str
    policy_id: int
    round: int
    kind: str
    cost: int
    labels: int


class Alias(TypedDict):
    """A named alias (e.g. ``production``) of a dataset's lineage."""

    dataset_id: int
    name: str
    policy_id: int
    #: Where it pointed before its last move (``None``: that move created it).
    previous_policy_id: Optional[int]
    moves: int
    moved_at: str


class AliasMove(TypedDict):
    """One move of an alias: who (the token), when, from which policy to which."""

    id: int
    from_policy_id: Optional[int]
    to_policy_id: int
    token_id: str
    token_name: str
    moved_at: str


class FeedbackSummary(TypedDict):
    dataset_id: int
    cost: Dict[str, int]
    count: Dict[str, int]
    labels: int
    inspections: int
    rounds: List[Dict[str, Any]]


class TokenInfo(TypedDict, total=False):
    id: str
    scope: Scope
    name: str
    created_at: str
    revoked: bool


class TokenCreated(TypedDict, total=False):
    id: str
    token: str
    scope: Scope
    name: str
