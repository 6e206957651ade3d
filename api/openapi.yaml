openapi: 3.1.0
info:
  title: hilt
  version: "1"
  summary: Training service for hierarchical imitation learning.
  description: |
    Upload demonstration traces, train hierarchical (HVIL) and flat policies on them, and roll the
    trained policies out step by step.

    Every error is `application/problem+json` (RFC 9457); a problem about a field of the request
    carries a JSON `pointer` to it (e.g. `/traces/3/steps/17/observation`).

    Every answer carries an `x-request-id` header: the request's own `x-request-id` when it sent
    one of 1–128 characters of `[A-Za-z0-9._:-]`, else one the server made. The server's log
    names each request by it.

    Every route but `/healthz`, `/readyz`, `/metrics`, `/openapi.json` and the dashboard's
    static assets (`/`, `/dashboard/*`) needs `Authorization: Bearer <token>`. Scopes nest:
    `read` < `write` < `admin`. Each operation
    names the scope it needs in `x-scope`.

    Listings are paginated with `?limit=` (1–500, default 50) and `?cursor=` (the `next_cursor`
    of the previous page; `null` on the last page).

    Limits: request bodies are capped (413); a server handling `--max-in-flight` requests answers
    any other request but the health, metrics and spec routes 429 with `Retry-After`; a request
    that takes longer than `--request-timeout-secs` (reading its body included) is answered 503.

    Strict parsing: a JSON body is one JSON object and nothing after it but whitespace (text
    after it is a 400); wherever this spec says an object, an array is refused (422 at its
    pointer; `""` for the body itself); an NDJSON upload holds one trace a line (a second value
    on a line refuses the upload, naming the line). A refused upload stores nothing. An error
    quotes at most 64 characters of any value it echoes (then `…`).

    Connections: at most `--max-connections` (default 900) are open at once; past it new ones
    wait in the listen backlog. A connection that has not sent a request's line and headers
    within `--header-read-timeout-secs` (default 30; also how long an idle keep-alive
    connection stays open) is closed. A URI past 65,534 bytes is answered 414, a request head
    (line and headers) past 128 KiB 431, a malformed request line or header 400, all as
    problem+json. A method a path does not take is answered 405 with `Allow`, whatever the
    token (or none).

    A busy database is answered 503 with `Retry-After`, as is a request past the time limit: a
    request waits at most `--db-lock-wait-ms` (default 2,000) for a lock another writer holds
    (SQLite's busy timeout, PostgreSQL's `lock_timeout`), and a PostgreSQL connection limit is
    busy too.

    Revocation holds within `--revocation-secs` (default 30 s) on every server of a database:
    the token's requests are refused (401), its open job event streams end with an `error`
    event and its open sessions are closed. `HILT_ADMIN_TOKEN` must have at least 32
    characters.
  license:
    name: Apache-2.0
    identifier: Apache-2.0
servers:
  - url: http://127.0.0.1:8080
security:
  - bearer: []
tags:
  - name: health
  - name: datasets
  - name: jobs
  - name: policies
  - name: rollout
  - name: tokens
  - name: dashboard
  - name: interactive

paths:
  /healthz:
    get:
      tags: [health]
      operationId: healthz
      summary: The process is up.
      security: []
      x-scope: none
      responses:
        "200":
          description: Up.
          content:
            application/json:
              schema: {type: object, properties: {status: {const: ok}}}
  /readyz:
    get:
      tags: [health]
      operationId: readyz
      summary: The process can serve (its database answers and a training worker is alive).
      description: |
        503 when the database does not answer, or when workers are configured and none has
        looped in the last 10 s (a worker loops at least every 2 s, idle or training).
      security: []
      x-scope: none
      responses:
        "200":
          description: Ready.
          content:
            application/json:
              schema:
                type: object
                required: [status, database, workers]
                properties:
                  status: {const: ready}
                  database: {const: ok}
                  workers: {$ref: "#/components/schemas/Workers"}
        "503":
          description: Not ready; the problem says why and carries `workers`.
          content:
            application/problem+json:
              schema:
                allOf:
                  - {$ref: "#/components/schemas/Problem"}
                  - type: object
                    properties:
                      workers: {$ref: "#/components/schemas/Workers"}
  /metrics:
    get:
      tags: [health]
      operationId: metrics
      summary: Prometheus metrics (OpenMetrics text format, which Prometheus scrapes).
      description: |
        Among them: `hilt_http_requests_total` and `hilt_http_request_duration_seconds` (by
        route template, method and status), `hilt_jobs{status}` (jobs in the database, read at
        scrape time), `hilt_job_duration_seconds{status}` (wall time of the attempt that ended
        a job), `hilt_job_training_traces_per_second{job}` (each job training here),
        `hilt_sessions_open`, and counters of uploads, rollout steps, job outcomes and
        checkpoints.
      security: []
      x-scope: none
      responses:
        "200":
          description: Metrics (`version=1.0.0; charset=utf-8`), ending with `# EOF`.
          content:
            application/openmetrics-text:
              schema: {type: string}
  /openapi.json:
    get:
      tags: [health]
      operationId: openapi
      summary: This specification, as JSON.
      security: []
      x-scope: none
      responses:
        "200":
          description: The spec.
          content:
            application/json:
              schema: {type: object}

  /:
    get:
      tags: [dashboard]
      operationId: dashboard
      summary: The dashboard page (it asks for a token and calls this API with it).
      security: []
      x-scope: none
      responses:
        "200":
          description: "The asset, with `Cache-Control: no-cache`, an `ETag` and a `Content-Security-Policy` that allows this origin only."
          headers:
            ETag: {schema: {type: string}}
            Content-Security-Policy: {schema: {type: string}}
          content:
            text/html:
              schema: {type: string}
        "304":
          description: Unchanged since the `If-None-Match` ETag.
  /dashboard/app.js:
    get:
      tags: [dashboard]
      operationId: dashboardScript
      summary: The dashboard's script.
      security: []
      x-scope: none
      responses:
        "200":
          description: "The asset, with `Cache-Control: no-cache`, an `ETag` and a `Content-Security-Policy` that allows this origin only."
          headers:
            ETag: {schema: {type: string}}
            Content-Security-Policy: {schema: {type: string}}
          content:
            text/javascript:
              schema: {type: string}
        "304":
          description: Unchanged since the `If-None-Match` ETag.
  /dashboard/style.css:
    get:
      tags: [dashboard]
      operationId: dashboardStyle
      summary: The dashboard's style sheet.
      security: []
      x-scope: none
      responses:
        "200":
          description: "The asset, with `Cache-Control: no-cache`, an `ETag` and a `Content-Security-Policy` that allows this origin only."
          headers:
            ETag: {schema: {type: string}}
            Content-Security-Policy: {schema: {type: string}}
          content:
            text/css:
              schema: {type: string}
        "304":
          description: Unchanged since the `If-None-Match` ETag.
  /dashboard/favicon.svg:
    get:
      tags: [dashboard]
      operationId: dashboardIcon
      summary: The dashboard's icon.
      security: []
      x-scope: none
      responses:
        "200":
          description: "The asset, with `Cache-Control: no-cache`, an `ETag` and a `Content-Security-Policy` that allows this origin only."
          headers:
            ETag: {schema: {type: string}}
            Content-Security-Policy: {schema: {type: string}}
          content:
            image/svg+xml:
              schema: {type: string}
        "304":
          description: Unchanged since the `If-None-Match` ETag.
  /dashboard/envs/{module}:
    get:
      tags: [dashboard]
      operationId: dashboardEnvModule
      summary: >-
        The rollout viewer's drawing module of a built-in environment, `<preset>.js` (e.g.
        `bubblesort.js`), loaded by the page for datasets of that environment.
      parameters:
        - {name: module, in: path, required: true, schema: {type: string}}
      security: []
      x-scope: none
      responses:
        "200":
          description: "The asset, with `Cache-Control: no-cache`, an `ETag` and a `Content-Security-Policy` that allows this origin only."
          headers:
            ETag: {schema: {type: string}}
            Content-Security-Policy: {schema: {type: string}}
          content:
            text/javascript:
              schema: {type: string}
        "304":
          description: Unchanged since the `If-None-Match` ETag.
        "404": {$ref: "#/components/responses/Problem"}
  /v1/datasets:
    get:
      tags: [datasets]
      operationId: listDatasets
      x-scope: read
      parameters:
        - $ref: "#/components/parameters/limit"
        - $ref: "#/components/parameters/cursor"
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "200":
          description: A page of datasets, oldest first.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/DatasetPage"}
        "400": {$ref: "#/components/responses/Problem"}
        "401": {$ref: "#/components/responses/Problem"}
    post:
      tags: [datasets]
      operationId: createDataset
      summary: Create a dataset with its schema (or the BubbleSort preset).
      x-scope: write
      requestBody:
        required: true
        content:
          application/json:
            schema:
              oneOf:
                - allOf:
                    - {$ref: "#/components/schemas/Schema"}
                    - type: object
                      required: [name]
                      properties:
                        name: {type: string, minLength: 1, maxLength: 200}
                        hierarchy: {$ref: "#/components/schemas/DatasetHierarchy"}
                - type: object
                  required: [name, preset]
                  additionalProperties: false
                  properties:
                    name: {type: string, minLength: 1, maxLength: 200}
                    preset: {enum: [bubblesort, maze]}
                    hierarchy: {$ref: "#/components/schemas/DatasetHierarchy"}
            examples:
              preset_with_its_hierarchy:
                summary: BubbleSort's schema, annotated uploads replayed through its hierarchy
                value: {name: bubblesort, preset: bubblesort, hierarchy: bubblesort}
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "201":
          description: Created.
          headers:
            Location: {schema: {type: string}}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Dataset"}
        "400": {$ref: "#/components/responses/Problem"}
        "401": {$ref: "#/components/responses/Problem"}
        "403": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "415": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /v1/datasets/{id}:
    get:
      tags: [datasets]
      operationId: getDataset
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: The dataset with its trace and step counts.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Dataset"}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
    delete:
      tags: [datasets]
      operationId: deleteDataset
      summary: Delete a dataset with its traces and feedback.
      description: |
        The dataset's traces and feedback are deleted; the jobs and policies made from it keep
        their `dataset_id` (a policy trained on it still serves, and still names it), and every
        dataset route answers 404 for it from then on. While a job on the dataset is queued or
        running the answer is 409 and nothing is deleted: cancel the job first. A job submitted
        at the same moment is either queued first (and this is a 409) or refused; an upload
        still streaming in is refused (404) and stores nothing.
      x-scope: write
      parameters: [{$ref: "#/components/parameters/id"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "204": {description: Deleted.}
        "401": {$ref: "#/components/responses/Problem"}
        "403": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
  /v1/traces/{id}:
    delete:
      tags: [datasets]
      operationId: deleteTrace
      summary: Delete one trace (ids are in the upload's `trace_ids` and the traces listing).
      description: |
        The trace leaves its dataset and the dataset's counts. Policies trained on it keep
        serving. While a job on its dataset is queued or running the answer is 409 and nothing
        is deleted: cancel the job first. A job submitted at the same moment is either queued
        first (and this is a 409) or refused.
      x-scope: write
      parameters: [{$ref: "#/components/parameters/id"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "204": {description: Deleted.}
        "401": {$ref: "#/components/responses/Problem"}
        "403": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
  /v1/datasets/{id}/traces:
    get:
      tags: [datasets]
      operationId: listTraces
      x-scope: read
      parameters:
        - $ref: "#/components/parameters/id"
        - $ref: "#/components/parameters/limit"
        - $ref: "#/components/parameters/cursor"
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "200":
          description: A page of trace summaries, in upload order.
          content:
            application/json:
              schema:
                type: object
                properties:
                  items:
                    type: array
                    items:
                      type: object
                      properties:
                        id: {type: integer}
                        steps: {type: integer}
                        annotated: {type: boolean}
                        created_at: {type: string, format: date-time}
                  next_cursor: {type: [string, "null"]}
        "400": {$ref: "#/components/responses/Problem"}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
    post:
      tags: [datasets]
      operationId: uploadTraces
      summary: Upload traces, all or nothing.
      description: |
        `application/json` with `{"traces": [...]}`, or `application/x-ndjson` with one trace a
        line (`application/ndjson` and `application/jsonl` are taken too). The body streams; its
        limit is the server's `--max-upload-bytes` (256 MiB by default). Every trace is validated
        against the dataset's schema; one invalid trace rejects the whole upload with a pointer
        under `/traces/{index}` (for NDJSON, `index` counts the non-empty lines from 0, and
        `line` gives the 1-based line number). A line holding more than one JSON value (two
        traces, a trace and anything else) refuses the upload (400, naming the line); a trace
        given as an array instead of an object is refused (422).
      x-scope: write
      parameters: [{$ref: "#/components/parameters/id"}]
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [traces]
              additionalProperties: false
              properties:
                traces:
                  type: array
                  items: {$ref: "#/components/schemas/Trace"}
          application/x-ndjson:
            schema: {type: string, description: "One Trace object a line."}
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "201":
          description: Stored.
          content:
            application/json:
              schema:
                type: object
                properties:
                  inserted: {type: integer}
                  steps: {type: integer}
                  trace_ids: {type: array, items: {type: integer}}
        "400": {$ref: "#/components/responses/Problem"}
        "401": {$ref: "#/components/responses/Problem"}
        "403": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "415": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /v1/datasets/{id}/traces.ndjson:
    get:
      tags: [datasets]
      operationId: downloadTraces
      summary: The whole dataset as NDJSON, in upload order; it round-trips exactly.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: One Trace a line.
          content:
            application/x-ndjson:
              schema: {type: string}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
  /v1/datasets/{id}/policies:
    get:
      tags: [policies]
      operationId: listDatasetPolicies
      summary: Policies trained on this dataset.
      x-scope: read
      parameters:
        - $ref: "#/components/parameters/id"
        - $ref: "#/components/parameters/limit"
        - $ref: "#/components/parameters/cursor"
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "200":
          description: A page of policies.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/PolicyPage"}
        "400": {$ref: "#/components/responses/Problem"}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}

  /v1/datasets/{id}/feedback:
    get:
      tags: [interactive]
      operationId: getDatasetFeedback
      summary: The expert cost of the feedback aggregated in a dataset, by kind and per round.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: |
            `cost`: units by kind (one per label, one per inspection); `count`: pieces of
            feedback by kind; `labels` and `inspections`: the totals.
          content:
            application/json:
              schema:
                type: object
                properties:
                  dataset_id: {type: integer}
                  cost: {$ref: "#/components/schemas/FeedbackCost"}
                  count: {$ref: "#/components/schemas/FeedbackCost"}
                  labels: {type: integer}
                  inspections: {type: integer}
                  rounds:
                    type: array
                    items:
                      type: object
                      properties:
                        round: {type: integer}
                        cost: {$ref: "#/components/schemas/FeedbackCost"}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
  /v1/datasets/{id}/aliases:
    get:
      tags: [policies]
      operationId: listAliases
      summary: The dataset's policy aliases, by name.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: Every alias of the dataset.
          content:
            application/json:
              schema:
                type: object
                properties:
                  items: {type: array, items: {$ref: "#/components/schemas/Alias"}}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
  /v1/datasets/{id}/aliases/{name}:
    get:
      tags: [policies]
      operationId: getAlias
      summary: The policy an alias points at.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}, {$ref: "#/components/parameters/alias"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: The alias.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Alias"}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
    put:
      tags: [policies]
      operationId: moveAlias
      summary: Point an alias at a policy of the dataset's lineage (creating it).
      description: |
        A named alias (e.g. `production`) lets a deployed client roll out "the dataset's
        current policy" without changing its configuration: sessions, `act` and evaluation
        take the alias in place of a policy id. The move is one atomic statement, recorded in
        the alias's history with the token that moved it (id and name), when, and from which
        policy to which. Pointing it where it points already records nothing (200). The
        policy must have been trained on this dataset (422 at `/policy_id`). A name is 1 to
        64 letters, digits, `.`, `_` or `-`, starting with a letter or a digit (400).
      x-scope: write
      parameters: [{$ref: "#/components/parameters/id"}, {$ref: "#/components/parameters/alias"}]
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [policy_id]
              additionalProperties: false
              properties:
                policy_id: {type: integer}
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "201":
          description: Created, pointing at the policy.
          headers:
            Location: {schema: {type: string}}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Alias"}
        "200":
          description: Moved (or it pointed there already).
          headers:
            Location: {schema: {type: string}}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Alias"}
        "401": {$ref: "#/components/responses/Problem"}
        "403": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "415": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /v1/datasets/{id}/aliases/{name}/history:
    get:
      tags: [policies]
      operationId: getAliasHistory
      summary: Every move of an alias, newest first.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}, {$ref: "#/components/parameters/alias"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: The moves.
          content:
            application/json:
              schema:
                type: object
                properties:
                  dataset_id: {type: integer}
                  name: {type: string}
                  moves:
                    type: array
                    items:
                      type: object
                      required: [id, from_policy_id, to_policy_id, token_id, token_name, moved_at]
                      properties:
                        id: {type: integer}
                        from_policy_id: {type: [integer, "null"], description: "null: this move created the alias."}
                        to_policy_id: {type: integer}
                        token_id: {type: string, description: The id of the token that moved it.}
                        token_name: {type: string}
                        moved_at: {type: string, format: date-time}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
  /v1/datasets/{id}/aliases/{name}/sessions:
    post:
      tags: [rollout]
      operationId: createAliasSession
      summary: Start a rollout session of the policy an alias points at.
      description: As createSession on the alias's policy; the session keeps that policy when the alias moves.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}, {$ref: "#/components/parameters/alias"}]
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              additionalProperties: false
              properties:
                task: {type: array, items: {type: number}}
                sample:
                  type: boolean
                  default: false
                  description: "Continuous actions: draw each step's value from the policy's (squashed) Gaussian instead of answering its mean (the default, deterministic)."
                epsilon:
                  type: [number, "null"]
                  minimum: 0
                  maximum: 1
                  description: |
                    An hg-dagger-q policy only (422 at `/epsilon` for any other): its options act
                    ε-greedily with this ε (a random action with probability ε, else the greedy
                    one) so that the session explores; absent, the session is greedy (the
                    default). The meta-controller's choice of option stays greedy.
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "201":
          description: Opened.
          headers:
            Location: {schema: {type: string}}
          content:
            application/json:
              schema:
                type: object
                properties:
                  id: {type: string}
                  policy_id: {type: integer}
                  idle_timeout_seconds: {type: integer}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "415": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
  /v1/datasets/{id}/aliases/{name}/act:
    post:
      tags: [rollout]
      operationId: actAlias
      summary: Stateless rollout step of the policy an alias points at.
      description: |
        As act on the alias's policy. An episode started before the alias moved goes on with
        the policy it started on (one of the alias's last 16 targets), named in `policy_id`.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}, {$ref: "#/components/parameters/alias"}]
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [observation]
              additionalProperties: false
              properties:
                state: {type: [string, "null"]}
                task: {type: [array, "null"], items: {type: number}}
                observation: {type: array, items: {type: number}}
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: The action and the next state.
          content:
            application/json:
              schema:
                allOf:
                  - {$ref: "#/components/schemas/StepAnswer"}
                  - type: object
                    properties:
                      state: {type: string}
                      policy_id: {type: integer}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "415": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /v1/datasets/{id}/aliases/{name}/evaluate:
    post:
      tags: [policies]
      operationId: evaluateAlias
      summary: Evaluate the policy an alias points at (as evaluatePolicy).
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}, {$ref: "#/components/parameters/alias"}]
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              additionalProperties: false
              properties:
                dataset_id: {type: [integer, "null"]}
                max_traces: {type: [integer, "null"], minimum: 1}
                traces: {type: [array, "null"], items: {$ref: "#/components/schemas/Trace"}}
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: The evaluation, naming the policy evaluated.
          content:
            application/json:
              schema:
                type: object
                properties:
                  policy_id: {type: integer}
                  traces: {type: integer}
                  exact_match: {type: number}
                  per_step_accuracy: {type: number}
                  structure_recovery: {type: [number, "null"], description: "Hierarchical policies, on annotated traces: the fraction of steps at which the posterior's most likely call stack equals the annotation's, frame by frame (procedure, argument, step count, last callee); null when no trace is annotated."}
                  value_mse: {type: number, description: "Continuous actions: the mean squared error of the policy's values, per component, at the steps where it took the trace's continuous action (absent when none was reached). Such a step matches only when every component is within 0.1 of the trace's value, as a fraction of the half-width of its bounds (absolute for an unbounded component)."}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "415": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /v1/jobs:
    get:
      tags: [jobs]
      operationId: listJobs
      x-scope: read
      parameters:
        - $ref: "#/components/parameters/limit"
        - $ref: "#/components/parameters/cursor"
        - {name: dataset_id, in: query, schema: {type: integer, format: int64, minimum: -9223372036854775808, maximum: 9223372036854775807}}
        - {name: status, in: query, schema: {$ref: "#/components/schemas/JobStatus"}}
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "200":
          description: A page of jobs, oldest first.
          content:
            application/json:
              schema:
                type: object
                properties:
                  items: {type: array, items: {$ref: "#/components/schemas/Job"}}
                  next_cursor: {type: [string, "null"]}
        "400": {$ref: "#/components/responses/Problem"}
        "401": {$ref: "#/components/responses/Problem"}
    post:
      tags: [jobs]
      operationId: createJob
      summary: Queue a training job.
      description: |
        The hierarchy is validated against the dataset's schema, and every annotated trace the
        job will train on is replayed through it; a misfit is a 422 naming the field
        (`/hierarchy/...`, or `/hierarchy` with `trace_id` and `trace_pointer` for the first
        annotation that does not replay and `traces`, a list of `{trace_id, pointer, detail}`
        naming every one).
        `hvil` needs a hierarchy; the flat algorithms ignore it. An `hvil` job that gives neither
        `hierarchy` nor `preset` inherits its dataset's (the one given when the dataset was
        created; the job's answer carries it). A job may still give its own: it is checked
        against every annotated trace like any, so the same unannotated demos can train several
        skeletons.

        A job is queued only on the data it was checked against: a delete of the dataset that
        commits first makes it a 422 at `/dataset_id`, a delete of one of its traces while
        the job was being checked a 409 (submit it again); once it is queued, both deletes
        answer 409 until it ends.

        Every training parameter is checked here, so that an accepted job does not fail later
        for a reason that could have been seen now. Model sizes are capped: every width
        (`php_hidden`, `lstm_hidden`, `hidden`, `mlp`) at most 4096, bc-lstm's `layers` at most
        16 (`/config/model/<field>`). The job's peak training memory is estimated (parameters
        times their copies: weights, gradient, Adam's moments, the best model, a checkpoint,
        one gradient per thread; plus activations of `batch_size` copies of the dataset's
        longest trace, or of its 8 longest traces at once, times the model's widths; plus the
        loaded traces) and must fit the worker memory limit (`--worker-memory-mb`, default
        4096 MiB): past it, a 422 names the model field the parameters grow with, or
        `/config/batch_size` when a smaller batch fits, or `/dataset_id` when even one copy of
        the longest trace does not. An `hvil` job's dataset feedback (labelled rollouts) must
        fit its hierarchy (`/hierarchy`).

        A job whose training fails deterministically (its config, data and seed decide it) fails
        on that attempt with the reason; failures of the store and deaths of the worker process
        are retried up to `max_attempts`.
      x-scope: write
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [dataset_id, algorithm]
              additionalProperties: false
              properties:
                dataset_id: {type: integer}
                algorithm: {enum: [hvil, bc-lstm, bc-mlp, hg-dagger-q]}
                hierarchy: {oneOf: [{$ref: "#/components/schemas/Hierarchy"}, {type: "null"}]}
                preset: {enum: [bubblesort, maze, null]}
                config: {oneOf: [{$ref: "#/components/schemas/TrainConfig"}, {type: "null"}]}
                warm_start:
                  description: |
                    Start from this policy's weights (same algorithm, schema and hierarchy; its
                    model sizes replace `config.model`): a DAgger round retrains its predecessor.
                    An `hvil` job trains on the dataset's traces and on every labelled rollout
                    the dataset's feedback holds.
                  oneOf:
                    - type: object
                      required: [policy_id]
                      additionalProperties: false
                      properties:
                        policy_id: {type: integer}
                    - type: "null"
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "202":
          description: Queued.
          headers:
            Location: {schema: {type: string}}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Job"}
        "400": {$ref: "#/components/responses/Problem"}
        "401": {$ref: "#/components/responses/Problem"}
        "403": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "415": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /v1/jobs/{id}:
    get:
      tags: [jobs]
      operationId: getJob
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: The job with its live progress.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Job"}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
  /v1/jobs/{id}/cancel:
    post:
      tags: [jobs]
      operationId: cancelJob
      summary: Cancel a job.
      description: A queued job is cancelled at once (200); a running one stops at its next step (202).
      x-scope: write
      parameters: [{$ref: "#/components/parameters/id"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: Cancelled.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Job"}
        "202":
          description: The running job will stop at its next step.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Job"}
        "401": {$ref: "#/components/responses/Problem"}
        "403": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
  /v1/jobs/{id}/events:
    get:
      tags: [jobs]
      operationId: jobEvents
      summary: Server-sent events of a job's metrics.
      description: |
        `history` first, always (an array of Progress: the job's stored curve, by step, evenly
        thinned to at most 2048 reports; stored by whichever process trains it, and kept after
        it ends; the curve of the attempt that counts; `[]` for a job that never ran, e.g.
        queued or cancelled before it started), `status` (the Job) when its status changes,
        `progress` (the Progress) on every report while it runs, and a last `end` (the final
        Job) once it has ended; then the stream closes. A stream whose token is revoked ends
        (within `--revocation-secs`) with an `error` event saying so, as does one whose job can
        no longer be read.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: An event stream.
          content:
            text/event-stream:
              schema:
                description: "One server-sent event: `data` holds JSON (the reports so far in `history`, the job's progress in `progress`, the whole job in `status` and the last event, `end`)."
                type: object
                properties:
                  event: {type: string}
                  data: {type: string}
                  id: {type: string}
                  retry: {type: integer}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}

  /v1/policies:
    get:
      tags: [policies]
      operationId: listPolicies
      x-scope: read
      parameters:
        - $ref: "#/components/parameters/limit"
        - $ref: "#/components/parameters/cursor"
        - {name: dataset_id, in: query, schema: {type: integer, format: int64, minimum: -9223372036854775808, maximum: 9223372036854775807}}
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "200":
          description: A page of policies, oldest first.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/PolicyPage"}
        "400": {$ref: "#/components/responses/Problem"}
        "401": {$ref: "#/components/responses/Problem"}
  /v1/policies/{id}:
    get:
      tags: [policies]
      operationId: getPolicy
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: Metadata and metrics.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Policy"}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
  /v1/policies/{id}/weights:
    get:
      tags: [policies]
      operationId: getPolicyWeights
      summary: The weights, as safetensors.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: safetensors bytes.
          content:
            application/octet-stream:
              schema: {type: string, contentEncoding: binary}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
  /v1/policies/{id}/config.json:
    get:
      tags: [policies]
      operationId: getPolicyConfig
      summary: config.json, which rebuilds the models beside the weights.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: The policy config (algorithm, schema, hierarchy, model sizes).
          content:
            application/json:
              schema: {type: object}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
  /v1/policies/{id}/sessions:
    post:
      tags: [rollout]
      operationId: createSession
      summary: Start a rollout session.
      description: Sessions idle longer than the server's timeout are closed; the number open at once is capped (429).
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}]
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              additionalProperties: false
              properties:
                task: {type: array, items: {type: number}}
                sample:
                  type: boolean
                  default: false
                  description: "Continuous actions: draw each step's value from the policy's (squashed) Gaussian instead of answering its mean (the default, deterministic)."
                epsilon:
                  type: [number, "null"]
                  minimum: 0
                  maximum: 1
                  description: |
                    An hg-dagger-q policy only (422 at `/epsilon` for any other): its options act
                    ε-greedily with this ε (a random action with probability ε, else the greedy
                    one) so that the session explores; absent, the session is greedy (the
                    default). The meta-controller's choice of option stays greedy.
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "201":
          description: Opened.
          headers:
            Location: {schema: {type: string}}
          content:
            application/json:
              schema:
                type: object
                properties:
                  id: {type: string}
                  policy_id: {type: integer}
                  idle_timeout_seconds: {type: integer}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "415": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
        "429": {$ref: "#/components/responses/Problem"}
  /v1/policies/{id}/act:
    post:
      tags: [rollout]
      operationId: act
      summary: Stateless rollout step.
      description: |
        Start with `{task, observation}`; go on with `{state, observation}`, passing the `state`
        of the previous answer. The state is opaque and signed: it works only with this policy.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}]
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [observation]
              additionalProperties: false
              properties:
                state: {type: [string, "null"]}
                task: {type: [array, "null"], items: {type: number}}
                observation: {type: array, items: {type: number}}
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: The action and the next state.
          content:
            application/json:
              schema:
                allOf:
                  - {$ref: "#/components/schemas/StepAnswer"}
                  - type: object
                    properties:
                      state: {type: string}
                      policy_id: {type: integer, description: "The policy that took the step (through an alias: the one the episode started on)."}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "415": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /v1/policies/{id}/evaluate:
    post:
      tags: [policies]
      operationId: evaluatePolicy
      summary: Exact match, per-step accuracy and structure recovery on a dataset or on given traces.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/id"}]
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              additionalProperties: false
              properties:
                dataset_id: {type: [integer, "null"]}
                max_traces: {type: [integer, "null"], minimum: 1, description: "At most this many traces of the dataset (the first ones); 0 is refused at `/max_traces`."}
                traces: {type: [array, "null"], items: {$ref: "#/components/schemas/Trace"}}
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: The evaluation.
          content:
            application/json:
              schema:
                type: object
                properties:
                  policy_id: {type: integer}
                  traces: {type: integer}
                  exact_match: {type: number}
                  per_step_accuracy: {type: number}
                  structure_recovery: {type: [number, "null"], description: "Hierarchical policies, on annotated traces: the fraction of steps at which the posterior's most likely call stack equals the annotation's, frame by frame (procedure, argument, step count, last callee); null when no trace is annotated."}
                  value_mse: {type: number, description: "Continuous actions: the mean squared error of the policy's values, per component, at the steps where it took the trace's continuous action (absent when none was reached). Such a step matches only when every component is within 0.1 of the trace's value, as a fraction of the half-width of its bounds (absolute for an unbounded component)."}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "415": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}

  /v1/sessions/{id}:
    get:
      tags: [rollout]
      operationId: getSession
      description: |
        A session belongs to the token that opened it: for any other token (admin included)
        it is 404, as one that does not exist; the same holds for its step, delete and batch
        routes. Its trajectory and feedback also take any token of the write scope (a teacher
        reviewing rollouts a robot's token ran). A session whose rollout cannot go on (its step
        limit of 100,000 reached) is `done`.

        A session's rollout state lives on the server that opened it. A session that server
        no longer holds (it restarted, another server sharing the database holds it, or it
        idled out before it finished) is answered 410 with type
        `urn:hilt:problem:episode-must-restart`, here and on its step: open a new session and
        restart the episode. Session ids are recorded in the database and never handed out
        twice, across restarts and servers.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/key"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "410": {$ref: "#/components/responses/EpisodeMustRestart"}
        "200":
          description: The session.
          content:
            application/json:
              schema:
                type: object
                properties:
                  id: {type: string}
                  policy_id: {type: integer}
                  steps: {type: integer}
                  done: {type: boolean}
                  age_seconds: {type: number}
                  idle_seconds: {type: number}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
    delete:
      tags: [rollout]
      operationId: deleteSession
      x-scope: read
      parameters: [{$ref: "#/components/parameters/key"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "204": {description: Ended.}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
  /v1/sessions/{id}/step:
    post:
      tags: [rollout]
      operationId: step
      summary: Feed one observation; get the policy's action.
      description: |
        The step that finishes the session (`done`, or 409 when its rollout cannot go on)
        writes its recorded trajectory to the database before it is answered. 410: the
        server does not hold the session's rollout state (see getSession): the episode must
        restart.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/key"}]
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              oneOf:
                - {required: [observation]}
                - {required: [observation_f32]}
              additionalProperties: false
              properties:
                observation: {type: array, items: {type: number}}
                observation_f32:
                  type: string
                  format: byte
                  description: |
                    The observation in a compact form, instead of `observation`: the standard
                    base64 (padded) of its values as little-endian 32-bit floats, 4 bytes each,
                    every one finite (422 at `/observation_f32` otherwise, or when both are
                    given). For image observations: the maze's 867 floats decode from it in a
                    fraction of the JSON array's time (see the README, "Image observations").
                reward:
                  type: [number, "null"]
                  minimum: -1000000000
                  maximum: 1000000000
                  description: |
                    The reward the client's environment gave for the session's previous action
                    (422 at `/reward` on the session's first step, which has none). Stored with
                    the recorded trajectory when the session finishes: the replay data of
                    hg-dagger-q jobs on the policy's dataset (see the README, "hg-DAgger/Q",
                    "Over HTTP").
                terminated:
                  type: boolean
                  default: false
                  description: |
                    The environment ended the episode after the previous action: `observation`
                    is its last one, `reward` is required (422 at `/reward`), the policy takes no
                    step and the session finishes (the answer has `action: null`, `done: true`).
                    422 at `/terminated` on the first step.
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: The action (`null` for termination), whether the episode is over, and the call stack.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/StepAnswer"}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "410": {$ref: "#/components/responses/EpisodeMustRestart"}
        "415": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /v1/sessions/batch:
    post:
      tags: [rollout]
      operationId: batchStep
      summary: Step many sessions in one request (at most 1,024); each item succeeds or fails on its own, except that an item whose own fields are invalid (an empty session_id, a reward out of range, a malformed value) refuses the whole request with 422.
      x-scope: read
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [steps]
              additionalProperties: false
              properties:
                steps:
                  type: array
                  maxItems: 1024
                  items:
                    type: object
                    required: [session_id, observation]
                    additionalProperties: false
                    properties:
                      session_id: {type: string, minLength: 1}
                      observation: {type: array, items: {type: number}}
                      reward: {type: [number, "null"], minimum: -1000000000, maximum: 1000000000, description: "As step's `reward`."}
                      terminated: {type: boolean, default: false, description: "As step's `terminated`."}
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: One result per item, in order.
          content:
            application/json:
              schema:
                type: object
                properties:
                  results:
                    type: array
                    items:
                      type: object
                      properties:
                        session_id: {type: string}
                        ok: {type: boolean}
                        result: {$ref: "#/components/schemas/StepAnswer"}
                        error: {$ref: "#/components/schemas/Problem"}
        "401": {$ref: "#/components/responses/Problem"}
        "415": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}

  /v1/sessions/{id}/trajectory:
    get:
      tags: [interactive]
      operationId: getTrajectory
      summary: What a session's rollout did, step by step, with its call stack and decisions.
      description: |
        Every step: the observation, the action (`null`: terminated), the call stack when the
        action was taken and every call-stack decision (depth 0 is the root) with the frame it
        was taken in. `high_level` lists the root's decisions; `segments` what the root
        delegated (one per root call: its decisions and the step control came back). At most
        4,096 steps are recorded (`truncated` past that). A running session's trajectory is
        read from its server as it stands; a finished one's from the database, on any server
        sharing it and after a restart. 410: an unfinished session its server no longer holds.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/key"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: The trajectory.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Trajectory"}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "410": {$ref: "#/components/responses/EpisodeMustRestart"}
  /v1/sessions/{id}/finish:
    post:
      tags: [interactive]
      operationId: finishSession
      summary: End a session where it stands and store its trajectory.
      description: |
        For a rollout the client cuts off (its horizon, or its environment ended the episode
        before the policy stopped): the session is `done` from then on, not `terminated`, and
        its trajectory is written to the database, so it takes feedback. A finished session
        is left as it is (idempotent). Answers the trajectory. Takes the session's own token
        or any token of the write scope; no request body.
      x-scope: read
      parameters: [{$ref: "#/components/parameters/key"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: The finished trajectory.
          content:
            application/json:
              schema: {$ref: "#/components/schemas/Trajectory"}
        "401": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "410": {$ref: "#/components/responses/EpisodeMustRestart"}
  /v1/sessions/{id}/feedback:
    post:
      tags: [interactive]
      operationId: postFeedback
      summary: A teacher's feedback on a session's rollout, stored in a dataset with its cost.
      description: |
        Kinds (Le et al. 2018): `full_inspection` (did the episode succeed: `passed`),
        `full_labels` (the teacher's choice at any decisions), `high_level_labels` (at root
        decisions), `low_level_labels` (at decisions of one `segment`), `low_level_inspection`
        (did `segment` reach its subgoal: `passed`). A label names a decision of the trajectory
        (`step`, `decision`) and the teacher's `choice` for that frame: a callee's name, or
        `null` to return. Cost: one per label, one per inspection. Labels become training data
        of the dataset's `hvil` jobs (a job's `feedback_rounds` picks rounds).

        Feedback is on finished sessions only: one still running is refused 409 (finish it
        with `POST /v1/sessions/{id}/finish` to judge it as it stands). A finished session's
        trajectory is in the database, so its feedback works after a restart and on any
        server sharing the database.

        Idempotent by a natural key: feedback identical to one stored on the session (the
        same `dataset_id`, `round`, `kind`, `passed`, `segment` and `labels`, omitted fields
        as their defaults) is stored once; the repeat answers the stored one with 200.
      x-scope: write
      parameters: [{$ref: "#/components/parameters/key"}]
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [dataset_id, kind]
              additionalProperties: false
              properties:
                dataset_id: {type: integer}
                round: {type: integer, minimum: 0, default: 0}
                kind: {enum: [full_inspection, full_labels, high_level_labels, low_level_labels, low_level_inspection]}
                passed: {type: [boolean, "null"]}
                segment: {type: [integer, "null"], minimum: 0}
                labels:
                  type: [array, "null"]
                  items:
                    type: object
                    required: [step, decision, choice]
                    additionalProperties: false
                    properties:
                      step: {type: integer, minimum: 0}
                      decision: {type: integer, minimum: 0}
                      choice: {type: [string, "null"]}
                      arg: {type: [integer, "null"], minimum: 0}
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "201":
          description: Stored.
          headers:
            Location: {schema: {type: string}}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/FeedbackStored"}
        "200":
          description: Identical feedback was stored already; this is it.
          headers:
            Location: {schema: {type: string}}
          content:
            application/json:
              schema: {$ref: "#/components/schemas/FeedbackStored"}
        "401": {$ref: "#/components/responses/Problem"}
        "403": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}
        "409": {$ref: "#/components/responses/Problem"}
        "415": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /v1/tokens:
    get:
      tags: [tokens]
      operationId: listTokens
      x-scope: admin
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "200":
          description: Tokens (never their secrets).
          content:
            application/json:
              schema:
                type: object
                properties:
                  items:
                    type: array
                    items:
                      type: object
                      properties:
                        id: {type: string}
                        scope: {$ref: "#/components/schemas/Scope"}
                        name: {type: string}
                        created_at: {type: string, format: date-time}
                        revoked: {type: boolean}
                  next_cursor: {type: "null"}
        "401": {$ref: "#/components/responses/Problem"}
        "403": {$ref: "#/components/responses/Problem"}
    post:
      tags: [tokens]
      operationId: createToken
      summary: Make a token; the answer is the only time its secret is shown.
      x-scope: admin
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [scope]
              additionalProperties: false
              properties:
                scope: {$ref: "#/components/schemas/Scope"}
                name: {type: string, maxLength: 200}
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "413": {$ref: "#/components/responses/Problem"}
        "415": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "201":
          description: Made.
          content:
            application/json:
              schema:
                type: object
                properties:
                  id: {type: string}
                  token: {type: string}
                  scope: {$ref: "#/components/schemas/Scope"}
                  name: {type: string}
        "401": {$ref: "#/components/responses/Problem"}
        "403": {$ref: "#/components/responses/Problem"}
        "422": {$ref: "#/components/responses/Problem"}
  /v1/tokens/{id}:
    delete:
      tags: [tokens]
      operationId: revokeToken
      summary: Revoke a token (servers stop honouring it within 30 s).
      description: |
        On the server that revokes it the token is refused at once and its sessions are closed;
        on every server of the database, within `--revocation-secs` (default 30 s), its
        requests are refused, its open event streams end with an `error` event and its
        sessions are closed. The bootstrap token (id `bootstrap`, from `HILT_ADMIN_TOKEN`) can
        be revoked too, and its revocation holds across restarts: a server started again with
        the same `HILT_ADMIN_TOKEN` does not honour it; only a new value makes a live
        bootstrap token again.
      x-scope: admin
      parameters: [{$ref: "#/components/parameters/key"}]
      responses:
        "405": {$ref: "#/components/responses/Problem"}
        "400": {$ref: "#/components/responses/Problem"}
        "204": {description: Revoked.}
        "401": {$ref: "#/components/responses/Problem"}
        "403": {$ref: "#/components/responses/Problem"}
        "404": {$ref: "#/components/responses/Problem"}

components:
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
      description: "`hilt_<id>_<secret>` tokens, or the bootstrap token from HILT_ADMIN_TOKEN."
  parameters:
    id:
      name: id
      in: path
      required: true
      schema: {type: integer, minimum: 1}
    key:
      name: id
      in: path
      required: true
      schema: {type: string}
    alias:
      name: name
      in: path
      required: true
      description: The alias's name.
      schema: {$ref: "#/components/schemas/AliasName"}
    limit:
      name: limit
      in: query
      schema: {type: integer, minimum: 1, maximum: 500, default: 50}
    cursor:
      name: cursor
      in: query
      description: "The `next_cursor` of the previous page (empty or absent: the first page)."
      schema: {type: string, pattern: "^[0-9]{0,18}$"}
  responses:
    Problem:
      description: A problem (RFC 9457).
      content:
        application/problem+json:
          schema: {$ref: "#/components/schemas/Problem"}
    EpisodeMustRestart:
      description: >-
        The session is lost: the server that held its rollout state restarted, another server
        sharing the database holds it, or it idled out before it finished. Open a new session
        and restart the episode.
      content:
        application/problem+json:
          schema:
            allOf:
              - {$ref: "#/components/schemas/Problem"}
              - type: object
                properties:
                  type: {const: "urn:hilt:problem:episode-must-restart"}
                  title: {const: "Episode must restart"}
                  status: {const: 410}
          example:
            type: "urn:hilt:problem:episode-must-restart"
            title: "Episode must restart"
            status: 410
            detail: >-
              the episode must restart: session 0f3c9a5e7b2d41a8c6e09d1f2b7a4c53 holds no rollout state on
              this server (its server restarted, another server sharing the database holds it,
              or it idled out); open a new session and start the episode again
  schemas:
    Workers:
      type: object
      required: [configured, alive]
      properties:
        configured: {type: integer, minimum: 0, description: "Training workers this process runs (`--workers`)."}
        alive: {type: integer, minimum: 0, description: "Those that looped in the last 10 s."}
    Problem:
      type: object
      required: [type, title, status, detail]
      properties:
        type: {type: string, examples: ["urn:hilt:problem:invalid-field"]}
        title: {type: string}
        status: {type: integer}
        detail: {type: string}
        pointer: {type: string, description: "JSON pointer to the offending field of the request."}
        errors:
          type: array
          items:
            type: object
            properties:
              pointer: {type: string}
              detail: {type: string}
    Scope: {enum: [read, write, admin]}
    Name:
      description: An action or procedure name.
      type: string
      pattern: "^[A-Za-z0-9_.-]{1,64}$"
    Schema:
      type: object
      required: [actions]
      anyOf:
        - {required: [observation_dim]}
        - {required: [observation_shape]}
      properties:
        observation_dim: {type: integer, minimum: 1, maximum: 65536, description: "Values per observation; may be left out when observation_shape is given (it is then the shape's product)."}
        observation_shape:
          type: array
          description: "Image observations: [channels, height, width], each at least 1, the product equal to observation_dim (at most 65536). An observation is the image flattened row-major: value (c, y, x) at index (c*H + y)*W + x. Models then embed observations through a convolutional encoder (see the job's config.model). Absent for flat observations."
          minItems: 3
          maxItems: 3
          items: {type: integer, minimum: 1}
        actions:
          type: array
          minItems: 1
          items:
            oneOf:
              - {$ref: "#/components/schemas/Name"}
              - type: object
                required: [name]
                properties:
                  name: {$ref: "#/components/schemas/Name"}
                  arg_choices:
                    type: integer
                    minimum: 0
                    maximum: 1024
                    default: 0
                    description: |
                      Values of the action's categorical argument (0: it takes none). Every
                      step taking the action gives its `arg`; every algorithm learns it:
                      `hvil` from an argument head of each procedure calling the action (the
                      argument conditioned on the call), `bc-mlp` and `bc-lstm` from an
                      argument head on their last hidden layer (conditioned on the action).
                      A rollout's step answers it in `arg`.
                  continuous:
                    type: object
                    required: [dim]
                    additionalProperties: false
                    description: |
                      A continuous action: every step taking it gives its `value`, `dim`
                      finite numbers within `[low[k], high[k]]` (both bounds given, or neither
                      for unbounded values). Not together with `arg_choices`. Every algorithm
                      learns it from a diagonal Gaussian, tanh-squashed into the bounds, whose
                      log-likelihood joins the action's: `hvil` from a value head of each
                      procedure calling the action, `bc-mlp` and `bc-lstm` from one on their
                      last hidden layer. A rollout's step answers it in `value` (the mean,
                      unless the session was created with `sample`).
                    properties:
                      dim: {type: integer, minimum: 1, maximum: 256}
                      low: {type: array, items: {type: number}}
                      high: {type: array, items: {type: number}}
                    example: {dim: 2, low: [-1, -1], high: [1, 1]}
        task_dim: {type: integer, minimum: 0, default: 0}
        goal:
          type: object
          required: [achieved, desired]
          additionalProperties: false
          description: |
            Optional: the goal of a goal-conditioned task, as observation dimensions (indices
            into the observation). `achieved`: where the agent is in goal space (a ball's
            position); `desired`: as many dimensions, in the same order, holding the goal it
            is commanded to reach. Both sit in the observation (as Gymnasium's goal
            environments put `achieved_goal` and `desired_goal` beside it), so a session
            feeds its goal with every observation. Each dimension exists and appears once
            (422 under `/goal`). A job's `config.relabel` relabels the demonstrations with
            goals they reached.
          properties:
            achieved: {type: array, minItems: 1, items: {type: integer, minimum: 0}}
            desired: {type: array, minItems: 1, items: {type: integer, minimum: 0}}
          example: {achieved: [0, 1], desired: [4, 5]}
        ordinal:
          type: object
          required: [size, blocks]
          additionalProperties: false
          description: |
            Optional: an invariance of the task. `blocks` one-hot blocks of the observation,
            each `size` dimensions starting at the listed index, over one alphabet of `size`
            ordered values, which the teacher's choices depend on only through their order
            (the `bubblesort` preset declares its two pointers' digits: `{size: 10, blocks:
            [0, 11]}`). Relabelling the values a demonstration shows by a strictly increasing
            map then gives a demonstration the teacher would have given as well (same actions
            and annotation), and training adds such images of each demonstration beside it
            (a job's `config.invariant_images`; by default 9 per demo while demos and images
            stay within 2,000 traces). A promise about the task: declared wrongly, it teaches
            the wrong task. `size` 2 to `observation_dim`; 1 to 1,024 blocks, each within the
            observation, none overlapping (422 under `/ordinal`).
          properties:
            size: {type: integer, minimum: 2}
            blocks: {type: array, minItems: 1, maxItems: 1024, items: {type: integer, minimum: 0}}
          example: {size: 10, blocks: [0, 11]}
    Dataset:
      allOf:
        - {$ref: "#/components/schemas/Schema"}
        - type: object
          properties:
            id: {type: integer}
            name: {type: string}
            trace_count: {type: integer}
            step_count: {type: integer}
            annotated_count: {type: integer}
            created_at: {type: string, format: date-time}
            preset:
              type: [string, "null"]
              description: The built-in environment whose schema this is (null for any other schema).
            hierarchy:
              oneOf: [{$ref: "#/components/schemas/Hierarchy"}, {type: "null"}]
              description: The hierarchy given at creation, which every annotated upload is replayed through (null when none was given).
    DatasetHierarchy:
      description: |
        Optional. The hierarchy the dataset's annotated traces must replay through: a hierarchy
        object, or a preset's name for that environment's hierarchy; checked against the
        dataset's schema (422 under `/hierarchy`). Every annotated trace uploaded to the dataset
        is then replayed through it, and an upload holding one that does not replay is refused
        whole with 422, the pointer naming the trace, the step and the decision
        (`/traces/N/annotation/K/J`). Without it, annotated uploads are checked against the
        schema only, and a job names every annotated trace its hierarchy cannot replay.
      oneOf:
        - {enum: [bubblesort, maze]}
        - {$ref: "#/components/schemas/Hierarchy"}
    DatasetPage:
      type: object
      properties:
        items: {type: array, items: {$ref: "#/components/schemas/Dataset"}}
        next_cursor: {type: [string, "null"]}
    Trace:
      type: object
      required: [steps]
      additionalProperties: false
      properties:
        task: {type: array, items: {type: number}}
        steps:
          type: array
          minItems: 2
          description: The last step's action is null (termination).
          items:
            type: object
            required: [observation, action]
            additionalProperties: false
            properties:
              observation: {type: array, items: {type: number}}
              action: {type: [string, "null"]}
              arg: {type: integer, minimum: 0, description: "The action's argument, in `0..arg_choices`: required for an action that takes one, refused for one that does not."}
              value: {type: array, items: {type: number}, description: "The continuous action's value: exactly its `dim` finite numbers, each within its bounds; required for a continuous action, refused for any other step (422 at `/traces/N/steps/T/value[/K]`)."}
        annotation:
          type: array
          description: |
            The teacher's call-stack decisions, one list per step: a procedure or action name,
            `[name, arg]`, or null (the top procedure returns). Each step's list ends with its
            action; the final step's holds only returns, one per frame still open.

            - The frames the previous action leaves open stay open: a procedure that returns
              after the previous step's action returns at the start of *this* step's list
              (`[null, "grab"]`: the frame that took the last action returns, then its caller
              takes `grab`).
            - A procedure cannot return before its first step: a frame opened in this list must
              call something (a procedure or an action) before a `null` can close it.
            - A step takes at most `2 × depth + 1` decisions (returns up to the root, then calls
              down to an action), `depth` being the hierarchy's longest chain of procedures.
            - The root never returns before the final step.

            Three levels (`tidy` calls `move_one`; `move_one` calls `walk`, `grab`, `put`;
            `walk` calls `step`), for the actions `step, step, grab, step, put, null`:
            `[["move_one","walk","step"], ["step"], [null,"grab"], ["walk","step"], [null,"put"], [null,null]]`.
            Annotations are replayed against the job's hierarchy when a job is created; one that
            does not replay is refused (422) with `trace_id` and `trace_pointer`, e.g.
            `/annotation/3/1` for a `walk` returning before its first step.
          items:
            type: array
            items:
              oneOf:
                - {type: "null"}
                - {type: string}
                - {type: array, prefixItems: [{type: string}, {type: integer}]}
    Hierarchy:
      type: object
      required: [root, procedures]
      additionalProperties: false
      properties:
        root: {$ref: "#/components/schemas/Name"}
        procedures:
          type: array
          items:
            type: object
            required: [name, calls]
            additionalProperties: false
            properties:
              name: {$ref: "#/components/schemas/Name"}
              calls: {type: array, items: {$ref: "#/components/schemas/Name"}}
              clocked: {type: boolean, default: false, description: Whether the procedure reads its own step counter τ.}
              sees_last_call:
                type: boolean
                default: true
                description: |
                  Whether the procedure reads which callee it called last (one-hot, with
                  "none"), HVIL's own input. Off, it decides on its argument, τ if clocked,
                  and the observation alone, as Le et al.'s maze networks do: a policy that
                  reads its own last action can learn to repeat it rather than read the
                  observation, and rollouts of its own then teach it little.
              arg_size:
                type: integer
                minimum: 0
                maximum: 256
                default: 0
                description: |
                  Values of the procedure's categorical argument (0: none; the root takes the
                  task vector instead and must leave this 0). A caller chooses the argument
                  with the call (HVIL's argument head, conditioned on the callee) and the
                  procedure reads it one-hot beside its frame. On unannotated traces HVIL
                  infers it with the rest of the call stack (the posterior chooses callee and
                  argument together); an annotation gives it as `["name", arg]` and it is
                  supervised.
    TrainConfig:
      type: object
      additionalProperties: false
      description: Every field has a default. These limits are the trainer's own (one validation serves the API and the trainer).
      properties:
        steps: {type: integer, minimum: 1, default: 50000, description: Training traces to see in all.}
        batch_size: {type: integer, minimum: 1, maximum: 1024, default: 4}
        seed: {type: integer, minimum: 0, default: 0}
        max_traces: {type: [integer, "null"], minimum: 1, description: Use at most this many traces (the first ones).}
        validation_split: {type: number, minimum: 0, maximum: 0.9, default: 0}
        eval_every: {type: integer, minimum: 1, default: 2000}
        patience: {type: integer, minimum: 0, default: 0}
        checkpoint_every: {type: integer, minimum: 1, default: 5000}
        learning_rate: {type: number, exclusiveMinimum: 0, maximum: 1, default: 0.001}
        lr_schedule: {type: string, enum: [constant, cosine], default: constant, description: "How the learning rate moves over each restart's steps: constant, or cosine from learning_rate down to a twentieth of it at the last step."}
        weight_decay: {type: number, minimum: 0, default: 0.001}
        threads: {type: integer, minimum: 1, maximum: 64, default: 1, description: Threads for one job (data-parallel over the batch).}
        restarts: {type: integer, minimum: 1, maximum: 16, default: 1, description: "Models trained from different seeds one after the other; the best validation score or else the lowest training objective is kept (with select, the best held-out figure). steps counts per restart."}
        select:
          oneOf: [{$ref: "#/components/schemas/SelectConfig"}, {type: "null"}]
          description: "Model selection on held-out demonstrations (omitted or null: none). See SelectConfig."
        feedback_rounds:
          type: [array, "null"]
          minItems: 1
          maxItems: 1000
          uniqueItems: true
          items: {type: integer, minimum: 0}
          description: "Train on the teacher's feedback of these interactive rounds only (omitted or null: every round). Checked at submit: 1 to 1,000 distinct rounds, each >= 0."
        invariant_images:
          type: [integer, "null"]
          minimum: 0
          maximum: 64
          description: |
            Images per training demonstration under the invariance the dataset's schema
            declares (its `ordinal` blocks relabelled by a random strictly increasing map,
            drawn from the seed and the demo's content), trained on beside the demos (never
            beside validation or held-out ones); every algorithm. Omitted or null: 9 when the
            schema declares an invariance, as long as demos and images stay within 2,000
            traces (fewer per demo past that, none from 2,000 demos), else 0. Checked at
            submit (422 at `/config/invariant_images`): a positive count needs the schema's
            `ordinal`, and demos × (1 + count) at most 100,000 traces. The job's
            `metrics.invariant_images` says how many it used.
        relabel:
          type: [object, "null"]
          additionalProperties: false
          required: [strategy]
          description: |
            Goal-conditioned behaviour cloning with hindsight relabelling: before training,
            each of the job's demonstrations (the first `max_traces`) is rewritten with goals
            it reached, in the `desired` observation dimensions of its schema's `goal` (a
            dataset without `goal` is refused at submit, 422 at `/config/relabel`). `final`:
            the demonstration, every step's desired goal set to the achieved goal of its last
            observation. `future`: that, and `k` prefixes of it, each cut at a step `j` drawn
            (distinct, from the seed) from `1..T`, terminating there, every step's desired goal
            set to the achieved goal at `j`. `keep_original` also keeps each demonstration as
            uploaded. Works with every algorithm (the relabelled set is what trains; cut
            prefixes train unannotated). A served policy is conditioned on the goal the
            session's observations carry in their `desired` dimensions.
          properties:
            strategy: {type: string, enum: [final, future]}
            k: {type: integer, minimum: 1, maximum: 64, default: 4}
            keep_original: {type: boolean, default: false}
          example: {strategy: future, k: 4}
        model:
          type: [object, "null"]
          description: |
            Model sizes, algorithm-specific. Omitted fields take these defaults (the papers'
            where they give one); unknown fields are refused; sizes are at least 1. A job whose
            `training_fit.underfits` is true usually wants a larger size here.

            - **hvil** (`src/learn/hvil/model.rs`):
              `php_hidden` (128; the paper: 16): hidden units of every procedure's MLP
              (`[features ‖ context] → hidden → choices`), the size that decides whether the
              policy fits its demos; `php_linear` (false): a linear path from every
              procedure's input to its choice logits beside the hidden layer;
              `train_posterior` (true): annotated traces train the posterior beside the
              generator; false trains the generator alone on them (the same updates, at the
              generator's cost), the posterior then learning from unannotated traces only
              (a flat hierarchy's posterior, with no call to infer, is never trained on
              them; with continuous actions the field has no effect);
              `lstm_hidden` (32): units of each direction of the posterior's bidirectional LSTM;
              `score_baseline` (false): subtract a running mean of the KL still to come from the
              score-function weights (unbiased, lower variance; off in the authors' method);
              `shared_encoder` (true): the generator's procedures share one convolutional
              encoder (false: each has its own); `posterior_samples` (4, at most 16; the paper: 1): call
              stacks sampled from the posterior per training trace, the trace's loss their
              mean, each sample's score-function weights less its siblings' mean (a
              leave-one-out control variate; replaces `score_baseline`); `conv` (below);
              `option_encoder` (null): image observations only, the encoder of the
              procedures below the root, one shared by them, while the root reads the image
              through `conv` — an object `{"conv": {…}, "crop": {"size": 9, "channel": 0}}`
              (`conv` as below; `crop` (null): an odd `size` (at most 65) window of the
              image centred on the cell where `channel` is largest in magnitude, zeros
              outside the image: an egocentric view for options that need only the
              agent's neighbourhood).
            - **bc-lstm** (`src/learn/baselines/bc_lstm.rs`): `hidden` (64): units of every
              LSTM layer; `layers` (4): stacked LSTM layers; `mlp` (64): units of the input and
              output MLPs; `conv` (below).
            - **bc-mlp** (`src/learn/baselines/bc_mlp.rs`): `hidden` (64): units of both hidden
              layers of `[task ‖ o_t] → hidden → hidden → actions + 1`; `conv` (below).
            - **hg-dagger-q** (`src/learn/hgq/`): `meta` {`conv`, `hidden` (128), …}: the
              meta-controller over the root's options; `q` {`conv`, `crop` (9: the window of an
              image observation the option reads; `null` for flat observations, which a job
              refuses otherwise at `/config/model/q/crop`), `crop_channel`, `hidden` (64)}: each
              option's Q-network; `learning` {`gamma` (0.99), `batch` (32: transitions drawn per
              option per batch), `target_sync` (250: batches between target-network copies),
              …}; `replay` {`capacity`, `alpha`, `beta`, `beta_updates`, `epsilon`}:
              prioritized replay. The job needs a hierarchy root → options → actions, high-level
              labels (annotated traces or labelled rollouts) and `validation_split` 0; its
              options learn from the rewards of the dataset's recorded sessions.
            - **conv**, every algorithm (`src/learn/conv.rs`), used only when the dataset's
              schema has an `observation_shape`: `blocks` ([32, 64]): output channels of each
              block of two `kernel × kernel` convolutions (the first padded, the second not)
              and a 2×2 max-pool, at most 6 blocks of 1 to 512; `kernel` (3): odd, at most 9;
              `dense` (256): the embedding's width, 1 to 4096; `grid` (null): a patch grid in
              place of the blocks (`src/learn/grid.rs`; `blocks` and `kernel` then unused),
              `{"patch": 5, "stride": 4, "channels": 32, "rounds": 8, "marker": 0}`: windows of
              `patch` (1 to 17) every `stride` (1 to `patch`) cells through `channels` (1 to
              256), `rounds` (at most 32) 3×3 convolutions across the grid, read out at the
              windows holding the largest-magnitude cell of channel `marker` and at the grid's
              maximum, then `dense` units (the maze: one cell per room, README "Maze");
              `beside` (null): a second encoder read beside this one, an object like
              `option_encoder`'s (`{"conv": {…}, "crop": {…}}`, its `conv` without a `beside`
              of its own), its embedding appended (e.g. the agent's window beside the patch
              grid, for a flat maze policy).
            - **value_std**, every algorithm, used only when the schema has continuous actions:
              `global` (the default): one learned log standard deviation per component of a
              continuous action's Gaussian, the same in every state; `state`: a linear head
              gives it from the same input as the mean.

            Sizes are at most 4096 (`php_hidden`, `lstm_hidden`, `hidden`, `mlp`) and 16
            (`layers`, `posterior_samples`).
    SelectConfig:
      type: object
      additionalProperties: false
      description: |
        Model selection on held-out demonstrations. The job holds out `holdout` of its training
        demos (drawn from `seed`; disjoint from the training and validation parts; reported in
        `Job.selection.held_out`), trains every candidate model × every restart on the rest,
        one after the other (`steps` each), scores each run on the held-out demos and keeps the
        best; `Job.selection` reports every run's figures and the choice. Refused at submit
        (pointer `/config/select/holdout`) when fewer than 2 demos remain after
        `validation_split`; refused with `warm_start` (a warm start has its policy's model).
        A job killed mid-sweep resumes in the run it was in.
      properties:
        holdout: {type: number, exclusiveMinimum: 0, maximum: 0.5, default: 0.2, description: "Fraction of the training demos held out (rounded; at least 1, and at least 1 left to train on)."}
        by:
          type: string
          enum: [log_likelihood, exact_match]
          default: log_likelihood
          description: "What ranks the runs: the mean held-out log-likelihood per demo (hvil: importance-sampled with `samples` posterior samples; the baselines: exact), or the held-out exact match, ties broken by the log-likelihood."
        candidates:
          type: array
          maxItems: 8
          default: []
          items: {type: object}
          description: "Model configurations to choose from, each merged over config.model (a candidate's field replaces the same field there) and checked as config.model is (pointer /config/select/candidates/{i}/...). Empty: the configured model only, and the selection ranks its restarts. Candidates × restarts is at most 16."
        samples: {type: integer, minimum: 1, maximum: 16, default: 8, description: "hvil: posterior call stacks sampled per held-out demo for its log-likelihood estimate, log (1/K) sum_k p(x, z_k) / q(z_k | x); ignored by the baselines."}
        refit: {type: boolean, default: false, description: "Retrain the chosen model from its seed on all the training demos (held-out ones included) instead of keeping the run that was scored."}
        refit_from: {type: string, enum: [seed, chosen], default: seed, description: "Where a refit starts: `seed`, a fresh model from the chosen run's seed; `chosen`, the chosen run's trained weights, trained on for `steps` more traces on all the training demos (it stays in the optimum the selection chose). Only with refit: true (else 422 at /config/select/refit_from)."}
    Selection:
      type: object
      required: [by, holdout_traces, held_out, train_traces, chosen, refit, runs]
      description: What a model selection did (config.select).
      properties:
        by: {type: string, enum: [log_likelihood, exact_match]}
        holdout_traces: {type: integer, minimum: 1, description: Demos held out to score the runs.}
        held_out:
          type: array
          items: {type: integer, minimum: 0}
          description: Their positions among the job's traces (0-based, in upload order).
        train_traces: {type: integer, minimum: 1, description: Demos each run trained on.}
        chosen: {type: integer, minimum: 0, description: Index in runs of the kept run.}
        refit: {type: boolean, description: "Whether the kept policy was retrained on all the training demos (its figures are then not the chosen run's)."}
        runs:
          type: array
          items: {$ref: "#/components/schemas/SelectionRun"}
          description: Every candidate × restart, in the order they ran (candidate-major).
    SelectionRun:
      type: object
      required: [candidate, restart, model, log_likelihood, log_likelihood_per_step, exact_match, per_step_accuracy, validation_exact_match]
      properties:
        candidate: {type: integer, minimum: 0, description: Index in config.select.candidates (0 when there are none).}
        restart: {type: integer, minimum: 0}
        model: {type: object, description: The full model configuration the run trained.}
        log_likelihood: {type: number, description: "Mean held-out log-likelihood per demo, in nats (higher is better)."}
        log_likelihood_per_step: {type: number}
        exact_match: {type: number, minimum: 0, maximum: 1, description: Fraction of the held-out demos the run reproduces exactly.}
        per_step_accuracy: {type: number, minimum: 0, maximum: 1}
        validation_exact_match: {type: [number, "null"]}
    Progress:
      type: object
      properties:
        step: {type: integer}
        total_steps: {type: integer}
        loss: {type: [number, "null"]}
        kl: {type: [number, "null"], description: "hvil only: the KL (negative ELBO) per trace of the last batch; null for the baselines, whose loss is their cross-entropy."}
        validation_exact_match: {type: [number, "null"]}
        best_validation_exact_match: {type: [number, "null"]}
        traces_per_second: {type: [number, "null"]}
        eta_seconds: {type: [number, "null"]}
    JobStatus: {enum: [queued, running, succeeded, failed, cancelled]}
    Job:
      type: object
      properties:
        id: {type: integer}
        dataset_id: {type: integer}
        algorithm: {type: string}
        status: {$ref: "#/components/schemas/JobStatus"}
        progress: {$ref: "#/components/schemas/Progress"}
        policy_id: {type: [integer, "null"]}
        error: {type: [string, "null"]}
        attempt:
          type: integer
          description: "The fencing token: bumped by every claim, never reused."
        max_attempts: {type: integer}
        failed_attempts:
          type: integer
          description: "Attempts that ended abnormally (lease expired, training error); at max_attempts the job fails."
        retry_at:
          type: [string, "null"]
          format: date-time
          description: "A queued job waiting out its retry backoff is not started before this time."
        resumed_from_step:
          type: [integer, "null"]
          description: "The checkpoint step the current (or last) attempt resumed from; null when it started at step 0."
        checkpoint_step:
          type: [integer, "null"]
          description: "The step of the job's latest checkpoint."
        attempts:
          type: array
          description: "Only in GET /v1/jobs/{id}: every attempt, oldest first."
          items: {$ref: "#/components/schemas/JobAttempt"}
        cancel_requested: {type: boolean}
        warm_start:
          oneOf:
            - type: object
              properties:
                policy_id: {type: integer}
            - type: "null"
        config: {$ref: "#/components/schemas/TrainConfig"}
        hierarchy: {oneOf: [{$ref: "#/components/schemas/Hierarchy"}, {type: "null"}]}
        created_at: {type: string, format: date-time}
        started_at: {type: [string, "null"], format: date-time}
        finished_at: {type: [string, "null"], format: date-time}
        heartbeat_at: {type: [string, "null"], format: date-time}
        training_fit:
          oneOf: [{$ref: "#/components/schemas/TrainingFit"}, {type: "null"}]
          description: A succeeded job's policy on its own training demos; null before the job succeeds (and for a job trained on labelled rollouts only).
        selection:
          oneOf: [{$ref: "#/components/schemas/Selection"}, {type: "null"}]
          description: "A succeeded job's model selection (config.select): every run's held-out figures and the choice. Absent without one."
    TrainingFit:
      type: object
      required: [traces, exact_match, per_step_accuracy, underfits, warning]
      description: |
        How well the kept policy reproduces its own training demos, measured when the job
        finishes on the first 200 traces of its training split (the validation split excluded),
        running the policy on each trace's observations as `POST /v1/policies/{id}/evaluate`
        does. A policy that reproduces fewer than 90% of them exactly **underfits**: it lacks
        the capacity or the training to imitate even the demos it saw, and held-out figures will
        be no better. Try a larger model (`config.model.php_hidden` for hvil, whose default of
        128 was chosen on BubbleSort; `hidden` for the baselines), more `steps`, or `restarts`
        (HVIL has local optima). A bc-mlp policy also underfits any task whose actions depend on
        more than the current observation: it is reactive.
      properties:
        traces: {type: integer, minimum: 1, description: Training traces evaluated.}
        exact_match: {type: number, minimum: 0, maximum: 1, description: Fraction of them the policy reproduces exactly, termination included.}
        per_step_accuracy: {type: number, minimum: 0, maximum: 1, description: Fraction of their steps whose action the policy predicts.}
        underfits: {type: boolean, description: exact_match is below 0.9.}
        warning: {type: [string, "null"], description: What underfitting means here and what to try; null when the policy fits.}
    JobAttempt:
      type: object
      required: [attempt, started_at, outcome]
      properties:
        attempt: {type: integer}
        worker_id: {type: [string, "null"]}
        started_at: {type: string, format: date-time}
        resumed_from_step: {type: [integer, "null"]}
        ended_at: {type: [string, "null"], format: date-time}
        outcome:
          description: "null while the attempt runs; retried: it failed and another attempt follows; released: handed back at shutdown."
          enum: [succeeded, failed, cancelled, retried, released, null]
        error: {type: [string, "null"]}
    Policy:
      type: object
      properties:
        id: {type: integer}
        job_id: {type: integer}
        dataset_id: {type: integer}
        algorithm: {type: string}
        config: {type: object}
        train_config: {$ref: "#/components/schemas/TrainConfig"}
        metrics:
          type: object
          description: "How the training ran: steps, stop_reason, train_traces (demos and labelled rollouts), validation_traces, best_step, final_loss, seconds, traces_per_second, and invariant_images (images per training demo trained on beside them, when there were any; see TrainConfig.invariant_images)."
        weights_bytes: {type: integer}
        created_at: {type: string, format: date-time}
        links:
          type: object
          properties:
            weights: {type: string}
            config: {type: string}
    PolicyPage:
      type: object
      properties:
        items: {type: array, items: {$ref: "#/components/schemas/Policy"}}
        next_cursor: {type: [string, "null"]}
    FeedbackStored:
      type: object
      properties:
        id: {type: integer}
        dataset_id: {type: integer}
        session_id: {type: string}
        policy_id: {type: integer}
        round: {type: integer}
        kind: {type: string}
        cost: {type: integer}
        labels: {type: integer}
    Alias:
      type: object
      required: [dataset_id, name, policy_id, previous_policy_id, moves, moved_at]
      properties:
        dataset_id: {type: integer}
        name: {$ref: "#/components/schemas/AliasName"}
        policy_id: {type: integer}
        previous_policy_id: {type: [integer, "null"], description: "Where it pointed before its last move; null: that move created it."}
        moves: {type: integer, minimum: 1, description: "Moves so far, its creation included."}
        moved_at: {type: string, format: date-time}
    AliasName:
      type: string
      pattern: "^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
      examples: [production]
    FeedbackCost:
      type: object
      properties:
        full_inspection: {type: integer}
        full_labels: {type: integer}
        high_level_labels: {type: integer}
        low_level_labels: {type: integer}
        low_level_inspection: {type: integer}
    DecisionRef:
      type: object
      properties:
        step: {type: integer}
        decision: {type: integer}
    Trajectory:
      type: object
      properties:
        session_id: {type: string}
        policy_id: {type: integer}
        task: {type: array, items: {type: number}}
        done: {type: boolean}
        terminated: {type: boolean}
        truncated: {type: boolean}
        steps:
          type: array
          items:
            type: object
            properties:
              observation: {type: array, items: {type: number}}
              action: {type: [string, "null"]}
              value: {type: array, items: {type: number}, description: "A continuous action's value, as the step answered it (absent otherwise)."}
              stack: {type: array, items: {type: string}}
              decisions:
                type: array
                items:
                  type: object
                  properties:
                    depth: {type: integer}
                    procedure: {type: string}
                    arg: {type: array, items: {type: number}}
                    tau: {type: integer}
                    last: {type: [string, "null"]}
                    choice: {type: [string, "null"]}
                    choice_arg: {type: integer}
        high_level: {type: array, items: {$ref: "#/components/schemas/DecisionRef"}}
        segments:
          type: array
          items:
            type: object
            properties:
              index: {type: integer}
              subgoal: {type: [string, "null"]}
              root: {$ref: "#/components/schemas/DecisionRef"}
              decisions: {type: array, items: {$ref: "#/components/schemas/DecisionRef"}}
              returned_at: {type: [integer, "null"]}
    StepAnswer:
      type: object
      required: [action, done, stack]
      properties:
        action: {type: [string, "null"], description: "The action's name; null for termination."}
        arg: {type: integer, description: "The action's argument, for an action that takes one (absent otherwise)."}
        value: {type: array, items: {type: number}, description: "The continuous action's value, within its bounds (absent for other actions): the Gaussian's squashed mean, or a draw from it in a session created with `sample`."}
        done: {type: boolean}
        stack: {type: array, items: {type: string}, description: "Procedure names, root first."}
