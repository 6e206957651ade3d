"""The HTTP client: one typed method per route of the hilt API (api/openapi.yaml).

Standard library only (``http.client``): one persistent keep-alive connection per thread, so a
rollout loop pays no TCP handshake per step; a refused request raises :class:`Problem`.
"""

from __future__ import annotations

import base64
import http.client
import itertools
import json
import math
import os
import socket
import struct
import threading
import time
import urllib.parse
from typing import (
    TYPE_CHECKING,
    Any,
    Callable,
    Dict,
    Iterable,
    Iterator,
    List,
    Mapping,
    Optional,
    Sequence,
    Tuple,
    Union,
)

from .errors import JobFailed, Problem, Timeout, UploadError
from .types import (
    ActAnswer,
    Alias,
    AliasMove,
    BatchResult,
    Dataset,
    Evaluation,
    Event,
    FeedbackCreated,
    FeedbackLabel,
    FeedbackSummary,
    Job,
    Page,
    Policy,
    SessionCreated,
    SessionInfo,
    StepAnswer,
    TokenCreated,
    TokenInfo,
    Trace,
    Uploaded,
)

if TYPE_CHECKING:  # the wrapper is built on demand, for type checkers only a name here
    from .policy import Policy as _Policy

JSON = Any
_FINAL = ("succeeded", "failed", "cancelled")


class Response:
    """A raw answer: status, headers (lower-cased names) and body bytes."""

    def __init__(self, status: int, headers: Dict[str, str], body: bytes) -> None:
        self.status = status
        self.headers = headers
        self.body = body

    def json(self) -> JSON:
        return json.loads(self.body) if self.body else None


def _problem(status: int, headers: Mapping[str, str], raw: bytes) -> Problem:
    try:
        body = json.loads(raw)
        if not isinstance(body, dict):
            raise ValueError
    except ValueError:
        body = {"status": status, "title": "", "detail": raw.decode("utf-8", "replace")}
    retry = headers.get("retry-after")
    try:
        retry_after = float(retry) if retry is not None else None
    except ValueError:
        retry_after = None
    return Problem(status, body, retry_after=retry_after, request_id=headers.get("x-request-id"))


class Client:
    """A client of one hilt server.

    Args:
        server: the server's base URL; default ``$HILT_SERVER`` or ``http://127.0.0.1:8080``.
        token: a bearer token (``hilt_<id>_<secret>`` or the admin token); default
            ``$HILT_TOKEN``.
        timeout: seconds a request may take (connect and each read).

    Every method raises :class:`~hilt_client.Problem` when the server refuses the request.
    Methods are safe to call from several threads (each thread has its own connection).
    """

    def __init__(
        self,
        server: Optional[str] = None,
        token: Optional[str] = None,
        *,
        timeout: float = 60.0,
    ) -> None:
        server = server or os.environ.get("HILT_SERVER") or "http://127.0.0.1:8080"
        self.server = server.rstrip("/")
        self.token = token if token is not None else os.environ.get("HILT_TOKEN")
        self.timeout = timeout
        url = urllib.parse.urlsplit(self.server)
        if url.scheme not in ("http", "https") or not url.hostname:
            raise ValueError(f"not an http(s) URL: {server!r}")
        self._https = url.scheme == "https"
        self._host = url.hostname
        self._port = url.port
        self._prefix = url.path.rstrip("/")
        self._local = threading.local()
        self._lock = threading.Lock()
        self._kept: "set[http.client.HTTPConnection]" = set()

    # ---------------------------------------------------------------- transport

    def _connect(self) -> http.client.HTTPConnection:
        cls = http.client.HTTPSConnection if self._https else http.client.HTTPConnection
        conn = cls(self._host, self._port, timeout=self.timeout)
        conn.connect()
        conn.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return conn

    def _headers(self, content_type: Optional[str], accept: str) -> Dict[str, str]:
        h = {"Accept": accept, "User-Agent": "hilt-client-python/0.1"}
        if self.token:
            h["Authorization"] = f"Bearer {self.token}"
        if content_type:
            h["Content-Type"] = content_type
        return h

    def request(
        self,
        method: str,
        path: str,
        *,
        query: Optional[Mapping[str, Any]] = None,
        json_body: JSON = None,
        body: Union[None, bytes, Iterable[bytes]] = None,
        content_type: Optional[str] = None,
        accept: str = "application/json",
    ) -> Response:
        """Sends one request; returns the answer, or raises :class:`Problem` for a 4xx/5xx.

        ``json_body`` is sent as JSON; ``body`` as is (an iterable of bytes is sent chunked,
        streaming, on a connection of its own).
        """
        target = self._prefix + path
        if query:
            q = {k: v for k, v in query.items() if v is not None}
            if q:
                target += "?" + urllib.parse.urlencode(q)
        if json_body is not None:
            body = json.dumps(json_body, separators=(",", ":")).encode()
            content_type = content_type or "application/json"
        headers = self._headers(content_type, accept)
        if body is not None and not isinstance(body, (bytes, bytearray)):
            # A stream: its own connection, chunked; it cannot be replayed.
            conn = self._connect()
            try:
                try:
                    conn.request(method, target, body=body, headers=headers, encode_chunked=True)
                except (BrokenPipeError, ConnectionResetError):
                    # The server answered before reading the whole body (it refuses an
                    # upload at its first bad trace) and closed: its answer is waiting.
                    pass
                return self._finish(conn.getresponse())
            finally:
                conn.close()
        for attempt in (0, 1):
            kept: Optional[http.client.HTTPConnection] = getattr(self._local, "conn", None)
            reused = kept is not None
            conn = kept if kept is not None else self._connect()
            if kept is None:
                with self._lock:
                    self._kept.add(conn)
            self._local.conn = conn
            try:
                conn.request(method, target, body=body, headers=headers)
                res = conn.getresponse()
            except (http.client.RemoteDisconnected, ConnectionResetError, BrokenPipeError):
                # A kept-alive connection the server closed while idle: once more, afresh.
                self._drop(conn)
                if reused and attempt == 0:
                    continue
                raise
            except BaseException:
                self._drop(conn)
                raise
            try:
                out = self._finish(res)
            finally:
                if res.will_close:
                    self._drop(conn)
            return out
        raise AssertionError("unreachable")

    def _finish(self, res: http.client.HTTPResponse) -> Response:
        raw = res.read()
        headers = {k.lower(): v for k, v in res.getheaders()}
        if res.status >= 400:
            raise _problem(res.status, headers, raw)
        return Response(res.status, headers, raw)

    def _stream(self, path: str, accept: str) -> Iterator[bytes]:
        """GETs ``path`` on a connection of its own and yields the body's lines as they come."""
        conn = self._connect()
        try:
            conn.request("GET", self._prefix + path, headers=self._headers(None, accept))
            res = conn.getresponse()
            if res.status >= 400:
                raw = res.read()
                raise _problem(res.status, {k.lower(): v for k, v in res.getheaders()}, raw)
            while True:
                line = res.readline()
                if not line:
                    return
                yield line
        finally:
            conn.close()

    def _json(self, method: str, path: str, **kw: Any) -> Any:
        return self.request(method, path, **kw).json()

    def _drop(self, conn: http.client.HTTPConnection) -> None:
        conn.close()
        self._local.conn = None
        with self._lock:
            self._kept.discard(conn)

    def close(self) -> None:
        """Closes the kept-alive connections of every thread (a later request opens anew)."""
        with self._lock:
            kept, self._kept = self._kept, set()
        for conn in kept:
            conn.close()
        self._local = threading.local()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _pages(
        self, fetch: Callable[[Optional[str]], Page]
    ) -> Iterator[Dict[str, Any]]:
        cursor: Optional[str] = None
        while True:
            page = fetch(cursor)
            yield from page["items"]
            cursor = page.get("next_cursor")
            if not cursor:
                return

    # ---------------------------------------------------------------- health

    def healthz(self) -> Dict[str, str]:
        """``GET /healthz``: the process is up."""
        return self._json("GET", "/healthz")

    def readyz(self) -> Dict[str, Any]:
        """``GET /readyz``: the database answers and a worker is alive (else a 503 Problem)."""
        return self._json("GET", "/readyz")

    def metrics(self) -> str:
        """``GET /metrics``: Prometheus metrics, OpenMetrics text."""
        return self.request("GET", "/metrics", accept="application/openmetrics-text").body.decode()

    def openapi(self) -> Dict[str, Any]:
        """``GET /openapi.json``: the server's API specification."""
        return self._json("GET", "/openapi.json")

    def dashboard_asset(self, name: str = "") -> bytes:
        """The dashboard's page (``""``: ``/``) or an asset under ``/dashboard/`` (e.g.
        ``"app.js"``, ``"envs/bubblesort.js"``)."""
        path = "/" if not name else "/dashboard/" + name.lstrip("/")
        return self.request("GET", path, accept="*/*").body

    # ---------------------------------------------------------------- datasets

    def list_datasets(self, *, limit: Optional[int] = None, cursor: Optional[str] = None) -> Page:
        """``GET /v1/datasets``: one page of datasets, oldest first."""
        return self._json("GET", "/v1/datasets", query={"limit": limit, "cursor": cursor})

    def iter_datasets(self, *, page_size: int = 100) -> Iterator[Dataset]:
        """Every dataset, following the cursor from page to page."""
        return self._pages(lambda c: self.list_datasets(limit=page_size, cursor=c))  # type: ignore[return-value]

    def create_dataset(
        self,
        name: str,
        *,
        preset: Optional[str] = None,
        observation_dim: Optional[int] = None,
        actions: Optional[Sequence[Union[str, Mapping[str, Any]]]] = None,
        task_dim: Optional[int] = None,
        hierarchy: Union[None, str, Mapping[str, Any]] = None,
        goal: Optional[Mapping[str, Sequence[int]]] = None,
        ordinal: Optional[Mapping[str, Any]] = None,
    ) -> Dataset:
        """``POST /v1/datasets``: a dataset with a built-in schema (``preset="bubblesort"``)
        or its own (``observation_dim``, ``actions``: names, ``{"name", "arg_choices"}``
        or a continuous action ``{"name", "continuous": {"dim", "low", "high"}}``,
        ``task_dim``). With a ``hierarchy`` (``{"root", "procedures"}`` or a preset's name),
        annotated uploads are replayed through it and refused whole when one does not fit.
        ``goal`` (``{"achieved": [dims], "desired": [dims]}``, observation dimensions)
        declares a goal-conditioned task, which a job can relabel in hindsight
        (``config={"relabel": {"strategy": "future"}}``). ``ordinal`` (``{"size": n,
        "blocks": [first dims]}``) declares one-hot blocks whose values matter only through
        their order: jobs then train on images of each demo with them relabelled in order
        (``config={"invariant_images": k}``, 9 by default)."""
        body: Dict[str, Any] = {"name": name}
        if hierarchy is not None:
            body["hierarchy"] = hierarchy if isinstance(hierarchy, str) else dict(hierarchy)
        if preset is not None:
            body["preset"] = preset
        if observation_dim is not None:
            body["observation_dim"] = observation_dim
        if actions is not None:
            body["actions"] = list(actions)
        if task_dim is not None:
            body["task_dim"] = task_dim
        if goal is not None:
            body["goal"] = {k: [int(d) for d in v] for k, v in goal.items()}
        if ordinal is not None:
            body["ordinal"] = dict(ordinal)
        return self._json("POST", "/v1/datasets", json_body=body)

    def get_dataset(self, dataset_id: int) -> Dataset:
        """``GET /v1/datasets/{id}``: the dataset with its trace and step counts."""
        return self._json("GET", f"/v1/datasets/{int(dataset_id)}")

    def delete_dataset(self, dataset_id: int) -> None:
        """``DELETE /v1/datasets/{id}``: delete the dataset, its traces and its feedback
        (policies trained on it keep serving and keep its id). 409 while a job on it is
        queued or running."""
        self.request("DELETE", f"/v1/datasets/{int(dataset_id)}")

    def delete_trace(self, trace_id: int) -> None:
        """``DELETE /v1/traces/{id}``: delete one trace (409 while a job on its dataset is
        queued or running)."""
        self.request("DELETE", f"/v1/traces/{int(trace_id)}")

    def list_traces(
        self, dataset_id: int, *, limit: Optional[int] = None, cursor: Optional[str] = None
    ) -> Page:
        """``GET /v1/datasets/{id}/traces``: one page of trace summaries, upload order."""
        return self._json(
            "GET",
            f"/v1/datasets/{int(dataset_id)}/traces",
            query={"limit": limit, "cursor": cursor},
        )

    def iter_traces(self, dataset_id: int, *, page_size: int = 500) -> Iterator[Dict[str, Any]]:
        """Every trace summary of a dataset, following the cursor."""
        return self._pages(lambda c: self.list_traces(dataset_id, limit=page_size, cursor=c))

    def upload_traces(
        self,
        dataset_id: int,
        traces: Iterable[Mapping[str, Any]],
        *,
        batch_traces: int = 1000,
        batch_bytes: int = 32 << 20,
    ) -> Uploaded:
        """``POST /v1/datasets/{id}/traces`` (NDJSON) from any iterable of traces, a generator
        included, in bounded batches: at most ``batch_traces`` traces and about
        ``batch_bytes`` bytes a request, each streamed as it is encoded. Memory stays bounded
        by one batch whatever the iterable's length.

        Each batch is all or nothing on the server. When one is refused this raises
        :class:`~hilt_client.UploadError`: its ``pointer`` counts traces from the first one
        given, and ``uploaded`` totals the batches stored before it. Returns the totals.
        """
        if batch_traces < 1 or batch_bytes < 1:
            raise ValueError("batch_traces and batch_bytes must be at least 1")
        total: Uploaded = {"inserted": 0, "steps": 0, "trace_ids": []}
        it = iter(traces)
        first = 0
        pending: Optional[bytes] = None
        while True:
            batch: List[bytes] = []
            size = 0
            if pending is not None:
                batch.append(pending)
                size = len(pending)
                pending = None
            for trace in it:
                line = json.dumps(trace, separators=(",", ":")).encode() + b"\n"
                if batch and (len(batch) >= batch_traces or size + len(line) > batch_bytes):
                    pending = line
                    break
                batch.append(line)
                size += len(line)
            if not batch:
                return total
            try:
                up = self._json(
                    "POST",
                    f"/v1/datasets/{int(dataset_id)}/traces",
                    body=iter(batch),
                    content_type="application/x-ndjson",
                )
            except Problem as p:
                raise UploadError(p, first_index=first, uploaded=total) from None
            total["inserted"] += up["inserted"]
            total["steps"] += up["steps"]
            total["trace_ids"].extend(up["trace_ids"])
            first += len(batch)
            if pending is None:
                return total

    def download_traces(self, dataset_id: int) -> Iterator[Trace]:
        """``GET /v1/datasets/{id}/traces.ndjson``: every trace, streamed one line at a time
        (it round-trips: uploading them again stores the same traces)."""
        for line in self._stream(
            f"/v1/datasets/{int(dataset_id)}/traces.ndjson", "application/x-ndjson"
        ):
            if line.strip():
                yield json.loads(line)

    def dataset_policies(
        self, dataset_id: int, *, limit: Optional[int] = None, cursor: Optional[str] = None
    ) -> Page:
        """``GET /v1/datasets/{id}/policies``: a page of the policies trained on it."""
        return self._json(
            "GET",
            f"/v1/datasets/{int(dataset_id)}/policies",
            query={"limit": limit, "cursor": cursor},
        )

    def dataset_feedback(self, dataset_id: int) -> FeedbackSummary:
        """``GET /v1/datasets/{id}/feedback``: expert cost by kind, overall and per round."""
        return self._json("GET", f"/v1/datasets/{int(dataset_id)}/feedback")

    # ---------------------------------------------------------------- jobs

    def list_jobs(
        self,
        *,
        limit: Optional[int] = None,
        cursor: Optional[str] = None,
        dataset_id: Optional[int] = None,
        status: Optional[str] = None,
    ) -> Page:
        """``GET /v1/jobs``: a page of jobs, oldest first, optionally of one dataset/status."""
        return self._json(
            "GET",
            "/v1/jobs",
            query={"limit": limit, "cursor": cursor, "dataset_id": dataset_id, "status": status},
        )

    def iter_jobs(self, *, page_size: int = 100, **filters: Any) -> Iterator[Job]:
        """Every job (``dataset_id=``, ``status=`` filter), following the cursor."""
        return self._pages(lambda c: self.list_jobs(limit=page_size, cursor=c, **filters))  # type: ignore[return-value]

    def create_job(
        self,
        dataset_id: int,
        algorithm: str = "hvil",
        *,
        preset: Optional[str] = None,
        hierarchy: Optional[Mapping[str, Any]] = None,
        config: Optional[Mapping[str, Any]] = None,
        warm_start: Optional[int] = None,
    ) -> Job:
        """``POST /v1/jobs``: queue a training job. ``config`` is a TrainConfig (``steps``,
        ``seed``, ``batch_size``, ...); ``warm_start`` the id of the policy to start from (a
        DAgger round's retrain)."""
        body: Dict[str, Any] = {"dataset_id": int(dataset_id), "algorithm": algorithm}
        if preset is not None:
            body["preset"] = preset
        if hierarchy is not None:
            body["hierarchy"] = dict(hierarchy)
        if config is not None:
            body["config"] = dict(config)
        if warm_start is not None:
            body["warm_start"] = {"policy_id": int(warm_start)}
        return self._json("POST", "/v1/jobs", json_body=body)

    def get_job(self, job_id: int) -> Job:
        """``GET /v1/jobs/{id}``: the job, its live progress and its attempts."""
        return self._json("GET", f"/v1/jobs/{int(job_id)}")

    def cancel_job(self, job_id: int) -> Job:
        """``POST /v1/jobs/{id}/cancel``: a queued job is cancelled at once, a running one at
        its next step."""
        return self._json("POST", f"/v1/jobs/{int(job_id)}/cancel")

    def job_events(self, job_id: int) -> Iterator[Event]:
        """``GET /v1/jobs/{id}/events``: the job's server-sent events, live: ``history`` (the
        stored curve), ``status`` on each change, ``progress`` on every report, and a last
        ``end`` (the final job), after which the iterator stops."""
        event: Dict[str, Any] = {"event": "message", "data": [], "id": None}
        for raw in self._stream(f"/v1/jobs/{int(job_id)}/events", "text/event-stream"):
            line = raw.decode("utf-8").rstrip("\r\n")
            if not line:
                if event["data"]:
                    text = "\n".join(event["data"])
                    try:
                        data = json.loads(text)
                    except ValueError:
                        data = text
                    yield {"event": event["event"], "data": data, "id": event["id"]}
                event = {"event": "message", "data": [], "id": None}
                continue
            if line.startswith(":"):
                continue
            field, _, value = line.partition(":")
            value = value[1:] if value.startswith(" ") else value
            if field == "event":
                event["event"] = value
            elif field == "data":
                event["data"].append(value)
            elif field == "id":
                event["id"] = value

    def wait_job(
        self,
        job_id: int,
        *,
        timeout: Optional[float] = None,
        on_event: Optional[Callable[[Event], None]] = None,
        check: bool = True,
    ) -> Job:
        """Waits until the job ends, following its live events (``on_event`` sees each one);
        returns the final job. With ``check`` (the default), a job that did not succeed
        raises :class:`~hilt_client.JobFailed`. ``timeout``: seconds, else
        :class:`~hilt_client.Timeout`."""
        deadline = None if timeout is None else time.monotonic() + timeout
        job: Optional[Job] = None
        while job is None or job.get("status") not in _FINAL:
            if deadline is not None and time.monotonic() > deadline:
                raise Timeout(f"job {job_id} still {job and job.get('status')} after {timeout} s")
            try:
                for ev in self.job_events(job_id):
                    if on_event is not None:
                        on_event(ev)
                    if ev["event"] == "end":
                        job = ev["data"]
                        break
                    if deadline is not None and time.monotonic() > deadline:
                        break
            except (OSError, http.client.HTTPException):
                time.sleep(0.5)  # the stream broke (a restart, a proxy): read the state again
            if job is None or job.get("status") not in _FINAL:
                job = self.get_job(job_id)
        if check and job.get("status") != "succeeded":
            raise JobFailed(job)
        return job

    def train(
        self,
        dataset_id: int,
        algorithm: str = "hvil",
        *,
        timeout: Optional[float] = None,
        on_event: Optional[Callable[[Event], None]] = None,
        **job: Any,
    ) -> Job:
        """:meth:`create_job` then :meth:`wait_job`: the succeeded job (its ``policy_id``)."""
        created = self.create_job(dataset_id, algorithm, **job)
        return self.wait_job(created["id"], timeout=timeout, on_event=on_event)

    # ---------------------------------------------------------------- policies

    def list_policies(
        self,
        *,
        limit: Optional[int] = None,
        cursor: Optional[str] = None,
        dataset_id: Optional[int] = None,
    ) -> Page:
        """``GET /v1/policies``: a page of policies, oldest first."""
        return self._json(
            "GET",
            "/v1/policies",
            query={"limit": limit, "cursor": cursor, "dataset_id": dataset_id},
        )

    def iter_policies(self, *, page_size: int = 100, **filters: Any) -> Iterator[Policy]:
        """Every policy (``dataset_id=`` filter), following the cursor."""
        return self._pages(lambda c: self.list_policies(limit=page_size, cursor=c, **filters))  # type: ignore[return-value]

    def get_policy(self, policy_id: int) -> Policy:
        """``GET /v1/policies/{id}``: metadata and metrics."""
        return self._json("GET", f"/v1/policies/{int(policy_id)}")

    def policy_weights(self, policy_id: int) -> bytes:
        """``GET /v1/policies/{id}/weights``: the weights, safetensors bytes."""
        return self.request(
            "GET", f"/v1/policies/{int(policy_id)}/weights", accept="application/octet-stream"
        ).body

    def policy_config(self, policy_id: int) -> Dict[str, Any]:
        """``GET /v1/policies/{id}/config.json``: algorithm, schema, hierarchy, model sizes."""
        return self._json("GET", f"/v1/policies/{int(policy_id)}/config.json")

    def evaluate(
        self,
        policy_id: int,
        *,
        dataset_id: Optional[int] = None,
        traces: Optional[Sequence[Mapping[str, Any]]] = None,
        max_traces: Optional[int] = None,
    ) -> Evaluation:
        """``POST /v1/policies/{id}/evaluate``: exact match, per-step accuracy and structure
        recovery on a dataset's traces or on the given ones."""
        return self._json(
            "POST", f"/v1/policies/{int(policy_id)}/evaluate",
            json_body=_evaluate_body(dataset_id, traces, max_traces),
        )

    # ---------------------------------------------------------------- aliases

    def list_aliases(self, dataset_id: int) -> List[Alias]:
        """``GET /v1/datasets/{id}/aliases``: the dataset's policy aliases, by name."""
        return self._json("GET", f"/v1/datasets/{int(dataset_id)}/aliases")["items"]

    def get_alias(self, dataset_id: int, name: str) -> Alias:
        """``GET /v1/datasets/{id}/aliases/{name}``: the policy the alias points at."""
        return self._json("GET", _alias(dataset_id, name))

    def move_alias(self, dataset_id: int, name: str, policy_id: int) -> Alias:
        """``PUT /v1/datasets/{id}/aliases/{name}``: point the alias (e.g. ``production``) at
        ``policy_id``, a policy of the dataset, creating it if need be. Atomic; recorded in
        its history with this client's token."""
        return self._json(
            "PUT", _alias(dataset_id, name), json_body={"policy_id": int(policy_id)}
        )

    def alias_history(self, dataset_id: int, name: str) -> List[AliasMove]:
        """``GET /v1/datasets/{id}/aliases/{name}/history``: every move, newest first."""
        return self._json("GET", _alias(dataset_id, name) + "/history")["moves"]

    def create_alias_session(
        self,
        dataset_id: int,
        name: str,
        task: Optional[Sequence[float]] = None,
        *,
        sample: bool = False,
        epsilon: Optional[float] = None,
    ) -> SessionCreated:
        """``POST /v1/datasets/{id}/aliases/{name}/sessions``: a session of the policy the
        alias points at now (it keeps that policy when the alias moves); ``sample`` and
        ``epsilon`` as for :meth:`create_session`."""
        return self._json(
            "POST", _alias(dataset_id, name) + "/sessions",
            json_body=_session_body(task, sample or None, epsilon),
        )

    def act_alias(
        self,
        dataset_id: int,
        name: str,
        observation: Sequence[float],
        *,
        task: Optional[Sequence[float]] = None,
        state: Optional[str] = None,
    ) -> ActAnswer:
        """``POST /v1/datasets/{id}/aliases/{name}/act``: :meth:`act` on the policy the alias
        points at; an episode started before it moved goes on with its first policy (the
        answer's ``policy_id``)."""
        return self._json(
            "POST", _alias(dataset_id, name) + "/act",
            json_body=_act_body(observation, task, state),
        )

    def evaluate_alias(
        self,
        dataset_id: int,
        name: str,
        *,
        on_dataset: Optional[int] = None,
        traces: Optional[Sequence[Mapping[str, Any]]] = None,
        max_traces: Optional[int] = None,
    ) -> Evaluation:
        """``POST /v1/datasets/{id}/aliases/{name}/evaluate``: :meth:`evaluate` on the policy
        the alias points at (``on_dataset``: the dataset whose traces it is scored on)."""
        return self._json(
            "POST", _alias(dataset_id, name) + "/evaluate",
            json_body=_evaluate_body(on_dataset, traces, max_traces),
        )

    def policy(self, policy_id: int, *, mode: str = "session", sample: bool = False) -> "_Policy":
        """A :class:`~hilt_client.Policy` wrapper acting from observations (see there)."""
        from .policy import Policy as _P

        return _P(self, policy_id, mode=mode, sample=sample)

    # ---------------------------------------------------------------- rollout

    def create_session(
        self,
        policy_id: int,
        task: Optional[Sequence[float]] = None,
        *,
        sample: Optional[bool] = None,
        epsilon: Optional[float] = None,
    ) -> SessionCreated:
        """``POST /v1/policies/{id}/sessions``: a rollout session on ``task``. A continuous
        action's ``value`` is the Gaussian's mean unless ``sample`` (then a draw from it).
        ``epsilon`` (in [0, 1], an ``hg-dagger-q`` policy only, else 422 at ``/epsilon``):
        its options act ε-greedily, so that the session explores; absent, greedily."""
        return self._json(
            "POST", f"/v1/policies/{int(policy_id)}/sessions",
            json_body=_session_body(task, sample, epsilon),
        )

    def get_session(self, session_id: str) -> SessionInfo:
        """``GET /v1/sessions/{id}``: steps taken, done, age and idle time."""
        return self._json("GET", f"/v1/sessions/{_key(session_id)}")

    def delete_session(self, session_id: str) -> None:
        """``DELETE /v1/sessions/{id}``: end the session."""
        self.request("DELETE", f"/v1/sessions/{_key(session_id)}")

    def step(
        self,
        session_id: str,
        observation: Sequence[float],
        *,
        reward: Optional[float] = None,
        terminated: bool = False,
        compact: bool = False,
    ) -> StepAnswer:
        """``POST /v1/sessions/{id}/step``: one observation in, the policy's action out.

        ``compact``: send the observation as ``observation_f32`` (base64 of little-endian
        32-bit floats) instead of JSON numbers: the same answer, less for the server to decode
        on image observations.

        ``reward``: what the client's environment gave for the session's previous action
        (none on the first step), stored as replay data of ``hg-dagger-q`` jobs when the
        session finishes. ``terminated``: the environment ended the episode after the
        previous action; ``observation`` is its last one, ``reward`` is required, and the
        session finishes without a step of the policy (``action`` ``None``, ``done``). The
        server refuses a reward beyond ±10⁹, or either on the first step, with a 422 naming
        ``/reward`` or ``/terminated``; a reward that is not a finite number raises
        ``ValueError`` here (JSON has no NaN)."""
        return self._json(
            "POST",
            f"/v1/sessions/{_key(session_id)}/step",
            json_body=_step_body(observation, reward, terminated, compact),
        )

    def batch_step(
        self,
        steps: Iterable[
            Union[
                Tuple[str, Sequence[float]],
                Tuple[str, Sequence[float], Optional[float]],
                Tuple[str, Sequence[float], Optional[float], bool],
            ]
        ],
    ) -> List[BatchResult]:
        """``POST /v1/sessions/batch``: one step of each of many sessions (at most 1,024),
        given as ``(session_id, observation)`` pairs, or ``(session_id, observation,
        reward[, terminated])`` (as for :meth:`step`). Each item succeeds or fails on its
        own: a result holds ``ok`` and either ``result`` (the step's answer) or ``error`` (a
        problem object); an item whose own fields are invalid (a reward out of range, an
        empty session id) refuses the whole request, 422 at ``/steps/{i}/...``."""
        items = []
        for s, o, *env in steps:
            reward = env[0] if env else None
            terminated = bool(env[1]) if len(env) > 1 else False
            items.append({"session_id": s, **_step_body(o, reward, terminated)})
        return self._json("POST", "/v1/sessions/batch", json_body={"steps": items})["results"]

    def act(
        self,
        policy_id: int,
        observation: Sequence[float],
        *,
        task: Optional[Sequence[float]] = None,
        state: Optional[str] = None,
    ) -> ActAnswer:
        """``POST /v1/policies/{id}/act``: a stateless step. Start with ``task``, go on with
        the ``state`` of the previous answer (opaque, signed, for this policy only)."""
        return self._json(
            "POST", f"/v1/policies/{int(policy_id)}/act",
            json_body=_act_body(observation, task, state),
        )

    # ---------------------------------------------------------------- interactive

    def trajectory(self, session_id: str) -> Dict[str, Any]:
        """``GET /v1/sessions/{id}/trajectory``: what the rollout did, step by step, with its
        call stacks, decisions, high-level decisions and segments (see
        :class:`hilt_client.interactive.Trajectory` for a typed view)."""
        return self._json("GET", f"/v1/sessions/{_key(session_id)}/trajectory")

    def finish_session(self, session_id: str) -> Dict[str, Any]:
        """``POST /v1/sessions/{id}/finish``: end a session where it stands (a rollout cut off
        at the client's horizon: done, not terminated) and store its trajectory, which it
        answers; a finished session is left as it is. Feedback takes finished sessions only."""
        return self._json("POST", f"/v1/sessions/{_key(session_id)}/finish")

    def post_feedback(
        self,
        session_id: str,
        *,
        dataset_id: int,
        kind: str,
        round: int = 0,
        passed: Optional[bool] = None,
        segment: Optional[int] = None,
        labels: Optional[Sequence[FeedbackLabel]] = None,
    ) -> FeedbackCreated:
        """``POST /v1/sessions/{id}/feedback``: a teacher's feedback on a rollout, stored in
        ``dataset_id`` with its cost. Inspections (``full_inspection``,
        ``low_level_inspection``) take ``passed``; label kinds take ``labels``
        (``{"step", "decision", "choice"}``, choice ``None`` to return); low-level kinds
        name their ``segment``. The session must have finished (else 409). Identical
        feedback repeated is stored once: the repeat answers the stored one."""
        body: Dict[str, Any] = {"dataset_id": int(dataset_id), "kind": kind, "round": int(round)}
        if passed is not None:
            body["passed"] = bool(passed)
        if segment is not None:
            body["segment"] = int(segment)
        if labels is not None:
            body["labels"] = [dict(label) for label in labels]
        return self._json(
            "POST", f"/v1/sessions/{_key(session_id)}/feedback", json_body=body
        )

    # ---------------------------------------------------------------- tokens

    def list_tokens(self) -> List[TokenInfo]:
        """``GET /v1/tokens``: every token (never a secret). Needs an admin token."""
        return self._json("GET", "/v1/tokens")["items"]

    def create_token(self, scope: str, name: Optional[str] = None) -> TokenCreated:
        """``POST /v1/tokens``: a token of ``scope`` (read, write, admin); the answer is the
        only time its secret (``token``) is shown."""
        body: Dict[str, Any] = {"scope": scope}
        if name is not None:
            body["name"] = name
        return self._json("POST", "/v1/tokens", json_body=body)

    def revoke_token(self, token_id: str) -> None:
        """``DELETE /v1/tokens/{id}``: revoke a token."""
        self.request("DELETE", f"/v1/tokens/{_key(token_id)}")

    def with_token(self, token: str) -> "Client":
        """A client of the same server with another token."""
        return Client(self.server, token, timeout=self.timeout)


def _alias(dataset_id: int, name: str) -> str:
    return f"/v1/datasets/{int(dataset_id)}/aliases/{_key(name)}"


def _session_body(
    task: Optional[Sequence[float]], sample: Optional[bool], epsilon: Optional[float]
) -> Dict[str, Any]:
    body: Dict[str, Any] = {"task": [float(x) for x in task]} if task is not None else {}
    if sample is not None:
        body["sample"] = bool(sample)
    if epsilon is not None:
        body["epsilon"] = float(epsilon)
    return body


def _step_body(
    observation: Sequence[float],
    reward: Optional[float],
    terminated: bool,
    compact: bool = False,
) -> Dict[str, Any]:
    values = [float(x) for x in observation]
    body: Dict[str, Any]
    if compact:
        packed = struct.pack(f"<{len(values)}f", *values)
        body = {"observation_f32": base64.b64encode(packed).decode("ascii")}
    else:
        body = {"observation": values}
    if reward is not None:
        r = float(reward)
        if not math.isfinite(r):
            raise ValueError(f"reward must be a finite number, not {reward!r}")
        body["reward"] = r
    if terminated:
        body["terminated"] = True
    return body


def _act_body(
    observation: Sequence[float], task: Optional[Sequence[float]], state: Optional[str]
) -> Dict[str, Any]:
    body: Dict[str, Any] = {"observation": [float(x) for x in observation]}
    if state is not None:
        body["state"] = state
    elif task is not None:
        body["task"] = [float(x) for x in task]
    return body


def _evaluate_body(
    dataset_id: Optional[int],
    traces: Optional[Sequence[Mapping[str, Any]]],
    max_traces: Optional[int],
) -> Dict[str, Any]:
    body: Dict[str, Any] = {}
    if dataset_id is not None:
        body["dataset_id"] = int(dataset_id)
    if traces is not None:
        body["traces"] = list(traces)
    if max_traces is not None:
        body["max_traces"] = int(max_traces)
    return body


def _key(s: str) -> str:
    return urllib.parse.quote(str(s), safe="")


def batched(it: Iterable[Any], n: int) -> Iterator[List[Any]]:
    """Lists of at most ``n`` items of ``it``, in order."""
    it = iter(it)
    while True:
        chunk = list(itertools.islice(it, n))
        if not chunk:
            return
        yield chunk
