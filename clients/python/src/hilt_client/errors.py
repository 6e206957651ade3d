"""Errors: every refusal of the server is an RFC 9457 problem (``application/problem+json``)."""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional


class HiltError(Exception):
    """Base class of this package's errors."""


class Problem(HiltError):
    """A problem+json answer of the server.

    Attributes:
        status: the HTTP status (e.g. 422).
        title: the problem's short title (e.g. ``"Unprocessable Entity"``).
        detail: what is wrong, in a sentence.
        pointer: a JSON pointer to the offending field of the request (``/traces/3/steps/17``),
            or ``None`` when the problem is not about one field.
        type: the problem type URI (``urn:hilt:problem:...``).
        errors: further ``{"pointer", "detail"}`` entries, when the server gave several.
        retry_after: seconds from a ``Retry-After`` header (429, 503), if any.
        request_id: the ``x-request-id`` the server logged the request under.
        body: the whole problem object, extension members included.
    """

    def __init__(
        self,
        status: int,
        body: Mapping[str, Any],
        *,
        retry_after: Optional[float] = None,
        request_id: Optional[str] = None,
    ) -> None:
        self.status: int = int(body.get("status", status) or status)
        self.title: str = str(body.get("title", ""))
        self.detail: str = str(body.get("detail", ""))
        pointer = body.get("pointer")
        self.pointer: Optional[str] = str(pointer) if pointer is not None else None
        self.type: str = str(body.get("type", "about:blank"))
        self.errors: List[Dict[str, Any]] = list(body.get("errors") or [])
        self.retry_after = retry_after
        self.request_id = request_id
        self.body: Dict[str, Any] = dict(body)
        super().__init__(str(self))

    def __str__(self) -> str:
        where = f" (at {self.pointer})" if self.pointer else ""
        return f"{self.status} {self.title}: {self.detail}{where}"

    def __repr__(self) -> str:
        return (
            f"Problem(status={self.status!r}, title={self.title!r}, detail={self.detail!r}, "
            f"pointer={self.pointer!r})"
        )


class UploadError(Problem):
    """A refused batch of a batched upload (:meth:`hilt_client.Client.upload_traces`).

    The batches before it were stored (``uploaded``); this batch and the ones after were not.
    ``pointer`` names the trace in the caller's whole sequence (``/traces/{index}`` counts
    from the first trace given, not from the batch); ``batch_pointer`` is the server's own.
    """

    def __init__(self, problem: Problem, *, first_index: int, uploaded: Any) -> None:
        body = dict(problem.body)
        self.batch_pointer: Optional[str] = problem.pointer
        if problem.pointer and problem.pointer.startswith("/traces/"):
            rest = problem.pointer[len("/traces/") :]
            head, sep, tail = rest.partition("/")
            if head.isdigit():
                body["pointer"] = f"/traces/{int(head) + first_index}{sep}{tail}"
        super().__init__(
            problem.status, body, retry_after=problem.retry_after, request_id=problem.request_id
        )
        self.first_index = first_index
        self.uploaded = uploaded


class JobFailed(HiltError):
    """A job that ended without succeeding (failed or cancelled); ``job`` is its last state."""

    def __init__(self, job: Mapping[str, Any]) -> None:
        self.job = dict(job)
        super().__init__(
            f"job {job.get('id')} {job.get('status')}: {job.get('error') or 'no policy'}"
        )


class Timeout(HiltError):
    """Waiting for something took longer than the caller allowed."""
