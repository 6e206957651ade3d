"""hilt's own Schemathesis check, loaded through SCHEMATHESIS_HOOKS: every error answer
(4xx and 5xx) is application/problem+json (RFC 9457) whose `status` matches the response."""

import schemathesis


@schemathesis.check
def errors_are_problem_json(ctx, response, case):
    if response.status_code < 400:
        return None
    content_type = response.headers.get("content-type", [""])
    if isinstance(content_type, list):
        content_type = content_type[0] if content_type else ""
    media = content_type.split(";")[0].strip().lower()
    assert media == "application/problem+json", (
        f"a {response.status_code} answer is {content_type!r}, not application/problem+json"
    )
    body = response.json()
    assert isinstance(body, dict), "a problem is a JSON object"
    assert body.get("status") == response.status_code, (
        f"the problem's status {body.get('status')!r} is not the response's {response.status_code}"
    )
    for field in ("type", "title", "detail"):
        assert isinstance(body.get(field), str) and body[field], f"the problem lacks {field!r}"
    return None
