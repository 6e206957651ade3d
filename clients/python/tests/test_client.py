"""The package against a real `hilt serve` (see _server.py): every route through its typed
method, problems as exceptions, the Policy wrapper, and client-side DAgger/hg-DAgger rounds."""

from __future__ import annotations

import itertools
import json
import subprocess
import threading
import unittest
from typing import Any, Dict, List

import hilt_client
from hilt_client import Client, JobFailed, Problem, UploadError
from hilt_client.envs import bubblesort as bs

from ._server import hilt_bin, server

_shared: Dict[str, Any] = {}


def client() -> Client:
    if "client" not in _clients:
        url, token = server()
        _clients["client"] = Client(url, token, timeout=120)
    return _clients["client"]


_clients: Dict[str, Client] = {}


def tearDownModule() -> None:
    for c in _clients.values():
        c.close()


def demos(count: int, seed: int, annotated: bool = True) -> List[Dict[str, Any]]:
    rng = bs.random.Random(seed)
    out = []
    for _ in range(count):
        t = bs.demonstrate(bs.random_values(rng))
        if not annotated:
            t.pop("annotation")
        out.append(t)
    return out


def trained_hvil() -> Dict[str, int]:
    """A dataset of 20 annotated demos and a briefly trained HVIL policy, made once."""
    if not _shared:
        c = client()
        ds = c.create_dataset("py-shared", preset="bubblesort")
        c.upload_traces(ds["id"], demos(20, seed=3))
        job = c.train(ds["id"], "hvil", preset="bubblesort", config={"steps": 600, "seed": 1})
        _shared.update(dataset=ds["id"], policy=job["policy_id"], job=job["id"])
    return _shared


class Datasets(unittest.TestCase):
    def test_a_dataset_is_created_read_back_and_listed_page_by_page(self):
        c = client()
        made = [c.create_dataset(f"py-list-{i}", preset="bubblesort")["id"] for i in range(3)]
        own = c.create_dataset("py-own-schema", observation_dim=3, actions=["a", {"name": "b"}])
        self.assertEqual((own["observation_dim"], own["task_dim"]), (3, 0))
        self.assertEqual(c.get_dataset(made[0])["name"], "py-list-0")
        page = c.list_datasets(limit=2)
        self.assertEqual(len(page["items"]), 2)
        self.assertIsNotNone(page["next_cursor"])
        ids = [d["id"] for d in c.iter_datasets(page_size=2)]
        self.assertEqual(ids, sorted(ids))
        self.assertTrue(set(made + [own["id"]]) <= set(ids))

    def test_a_deleted_trace_leaves_the_counts_and_a_deleted_dataset_answers_404(self):
        c = client()
        ds = c.create_dataset("py-delete", preset="bubblesort", hierarchy="bubblesort")["id"]
        self.assertIsNotNone(c.get_dataset(ds)["hierarchy"])
        up = c.upload_traces(ds, demos(3, seed=13))
        c.delete_trace(up["trace_ids"][0])
        self.assertEqual(c.get_dataset(ds)["trace_count"], 2)
        with self.assertRaises(Problem) as e:
            c.delete_trace(up["trace_ids"][0])
        self.assertEqual(e.exception.status, 404)
        c.delete_dataset(ds)
        with self.assertRaises(Problem) as e:
            c.get_dataset(ds)
        self.assertEqual(e.exception.status, 404)

    def test_a_generator_of_traces_uploads_in_bounded_batches_and_downloads_identically(self):
        c = client()
        ds = c.create_dataset("py-upload", preset="bubblesort")["id"]
        pulled = []

        def gen():
            for t in demos(25, seed=11):
                pulled.append(t)
                yield t

        up = c.upload_traces(ds, gen(), batch_traces=10)
        self.assertEqual(up["inserted"], 25)
        self.assertEqual(len(up["trace_ids"]), 25)
        self.assertEqual(up["steps"], sum(len(t["steps"]) for t in pulled))
        self.assertEqual(c.get_dataset(ds)["trace_count"], 25)
        # Small byte bounds make one trace a batch; the totals are the same.
        ds2 = c.create_dataset("py-upload-bytes", preset="bubblesort")["id"]
        self.assertEqual(c.upload_traces(ds2, demos(3, seed=12), batch_bytes=1)["inserted"], 3)
        summaries = list(c.iter_traces(ds, page_size=7))
        self.assertEqual([s["id"] for s in summaries], up["trace_ids"])
        self.assertTrue(all(s["annotated"] for s in summaries))
        down = list(c.download_traces(ds))
        self.assertEqual(len(down), 25)
        self.assertEqual([len(t["steps"]) for t in down], [len(t["steps"]) for t in pulled])
        self.assertEqual([s["action"] for s in down[4]["steps"]], [s["action"] for s in pulled[4]["steps"]])
        self.assertEqual(down[4]["task"], pulled[4]["task"])

    def test_a_bad_trace_in_a_later_batch_names_its_index_in_the_whole_sequence(self):
        c = client()
        ds = c.create_dataset("py-upload-bad", preset="bubblesort")["id"]
        traces = demos(12, seed=13, annotated=False)
        traces[7]["steps"][2]["observation"] = [0.0] * 5  # 22 floats expected
        with self.assertRaises(UploadError) as e:
            c.upload_traces(ds, traces, batch_traces=5)
        err = e.exception
        self.assertEqual(err.status, 422)
        self.assertEqual(err.first_index, 5)
        self.assertTrue(err.batch_pointer.startswith("/traces/2/steps/2/observation"), err.batch_pointer)
        self.assertTrue(err.pointer.startswith("/traces/7/steps/2/observation"), err.pointer)
        self.assertEqual(err.uploaded["inserted"], 5)
        # The first batch is stored, the refused one is not (all or nothing per batch).
        self.assertEqual(c.get_dataset(ds)["trace_count"], 5)

    def test_a_goal_schema_reads_back_and_a_relabel_job_needs_one(self):
        c = client()
        goal = {"achieved": [0], "desired": [1]}
        ds = c.create_dataset("py-goal", observation_dim=2, actions=["left", "right"], goal=goal)
        self.assertEqual(c.get_dataset(ds["id"])["goal"], goal)
        plain = c.create_dataset("py-no-goal", observation_dim=2, actions=["left", "right"])
        walk = {
            "steps": [
                {"observation": [0.0, 1.0], "action": "right"},
                {"observation": [1.0, 1.0], "action": None},
            ]
        }
        for d in (ds, plain):
            c.upload_traces(d["id"], [walk])
        relabel = {"steps": 4, "relabel": {"strategy": "future", "k": 2}}
        with self.assertRaises(Problem) as e:
            c.create_job(plain["id"], "bc-mlp", config=relabel)
        self.assertEqual((e.exception.status, e.exception.pointer), (422, "/config/relabel"))
        job = c.train(ds["id"], "bc-mlp", config=relabel)
        self.assertEqual(job["config"]["relabel"]["strategy"], "future")
        self.assertIsNotNone(job["policy_id"])

    def test_an_ordinal_schema_reads_back_and_its_jobs_train_on_images(self):
        c = client()
        ordinal = {"size": 3, "blocks": [0, 3]}
        ds = c.create_dataset("py-ordinal", observation_dim=6, actions=["a", "b"], ordinal=ordinal)
        self.assertEqual(c.get_dataset(ds["id"])["ordinal"], ordinal)
        walk = {
            "steps": [
                {"observation": [1.0, 0.0, 0.0, 0.0, 0.0, 1.0], "action": "a"},
                {"observation": [0.0, 0.0, 1.0, 1.0, 0.0, 0.0], "action": None},
            ]
        }
        c.upload_traces(ds["id"], [walk])
        job = c.train(ds["id"], "bc-mlp", config={"steps": 4, "invariant_images": 2})
        policy = c.get_policy(job["policy_id"])
        self.assertEqual(policy["metrics"]["invariant_images"], 2)
        with self.assertRaises(Problem) as e:
            c.create_dataset("py-bad-ordinal", observation_dim=6, actions=["a"], ordinal={"size": 3, "blocks": [0, 2]})
        self.assertEqual((e.exception.status, e.exception.pointer), (422, "/ordinal/blocks/1"))


class Problems(unittest.TestCase):
    def test_a_refused_request_raises_a_problem_with_status_title_detail_and_pointer(self):
        c = client()
        with self.assertRaises(Problem) as e:
            c.create_dataset("py-bad", observation_dim=0, actions=["a"])
        p = e.exception
        self.assertEqual(p.status, 422)
        self.assertTrue(p.title)
        self.assertIn("observation_dim", p.pointer or "")
        self.assertTrue(p.detail)
        self.assertIn(p.pointer, str(p))
        with self.assertRaises(Problem) as e:
            c.get_dataset(10**9)
        self.assertEqual((e.exception.status, e.exception.pointer), (404, None))
        self.assertTrue(e.exception.request_id)
        with self.assertRaises(Problem) as e, c.with_token("not-a-token") as stranger:
            stranger.list_datasets()
        self.assertEqual(e.exception.status, 401)

    def test_health_metrics_spec_and_dashboard_answer(self):
        c = client()
        self.assertEqual(c.healthz()["status"], "ok")
        self.assertEqual(c.readyz()["status"], "ready")
        self.assertIn("# EOF", c.metrics())
        spec = c.openapi()
        self.assertIn("/v1/sessions/{id}/feedback", spec["paths"])
        self.assertIn(b"<html", c.dashboard_asset().lower())
        self.assertTrue(c.dashboard_asset("app.js"))
        self.assertTrue(c.dashboard_asset("envs/bubblesort.js"))

    def test_every_route_of_the_spec_has_a_method(self):
        # The operations of api/openapi.yaml, as the server serves it, against this package.
        covered = {
            "healthz": "healthz", "readyz": "readyz", "metrics": "metrics", "openapi": "openapi",
            "dashboard": "dashboard_asset", "dashboardScript": "dashboard_asset",
            "dashboardStyle": "dashboard_asset", "dashboardIcon": "dashboard_asset",
            "dashboardEnvModule": "dashboard_asset", "listDatasets": "list_datasets",
            "createDataset": "create_dataset", "getDataset": "get_dataset",
            "listTraces": "list_traces", "uploadTraces": "upload_traces",
            "deleteDataset": "delete_dataset", "deleteTrace": "delete_trace",
            "downloadTraces": "download_traces", "listDatasetPolicies": "dataset_policies",
            "getDatasetFeedback": "dataset_feedback", "listJobs": "list_jobs",
            "createJob": "create_job", "getJob": "get_job", "cancelJob": "cancel_job",
            "jobEvents": "job_events", "listPolicies": "list_policies", "getPolicy": "get_policy",
            "getPolicyWeights": "policy_weights", "getPolicyConfig": "policy_config",
            "createSession": "create_session", "act": "act", "evaluatePolicy": "evaluate",
            "getSession": "get_session", "deleteSession": "delete_session", "step": "step",
            "batchStep": "batch_step", "getTrajectory": "trajectory",
            "postFeedback": "post_feedback", "finishSession": "finish_session",
            "listAliases": "list_aliases", "getAlias": "get_alias", "moveAlias": "move_alias",
            "getAliasHistory": "alias_history", "createAliasSession": "create_alias_session",
            "actAlias": "act_alias", "evaluateAlias": "evaluate_alias",
            "listTokens": "list_tokens",
            "createToken": "create_token", "revokeToken": "revoke_token",
        }
        ops = {
            op["operationId"]
            for path in client().openapi()["paths"].values()
            for op in path.values()
            if isinstance(op, dict) and "operationId" in op
        }
        missing = sorted(o for o in ops if o not in covered)
        self.assertEqual(missing, [], "operations without a client method")
        for method in covered.values():
            self.assertTrue(callable(getattr(Client, method)), method)


class Jobs(unittest.TestCase):
    def test_a_job_is_waited_for_through_its_live_events_and_yields_a_policy(self):
        c = client()
        ds = c.create_dataset("py-job", preset="bubblesort")["id"]
        c.upload_traces(ds, demos(10, seed=5, annotated=False))
        job = c.create_job(ds, "bc-mlp", config={"steps": 400, "seed": 2, "eval_every": 100})
        self.assertEqual(job["status"], "queued")
        seen: List[str] = []
        done = c.wait_job(job["id"], on_event=lambda ev: seen.append(ev["event"]), timeout=120)
        self.assertEqual(done["status"], "succeeded")
        # Every stream starts with the stored curve (empty for a job still queued), ends with its end.
        self.assertEqual((seen[0], seen[-1]), ("history", "end"))
        # Subscribed once it has ended: the stored curve, then the end.
        late = list(c.job_events(job["id"]))
        self.assertEqual([e["event"] for e in late], ["history", "end"])
        self.assertEqual(late[0]["data"][-1]["step"], 400)
        self.assertEqual(late[1]["data"]["status"], "succeeded")
        pid = done["policy_id"]
        p = c.get_policy(pid)
        self.assertEqual((p["dataset_id"], p["algorithm"]), (ds, "bc-mlp"))
        weights = c.policy_weights(pid)
        self.assertEqual(len(weights), p["weights_bytes"])
        header = int.from_bytes(weights[:8], "little")  # safetensors: a JSON header first
        self.assertIsInstance(json.loads(weights[8 : 8 + header]), dict)
        self.assertEqual(c.policy_config(pid)["schema"]["observation_dim"], 22)
        self.assertEqual([q["id"] for q in c.dataset_policies(ds)["items"]], [pid])
        self.assertIn(pid, [q["id"] for q in c.iter_policies(dataset_id=ds)])
        self.assertEqual([j["id"] for j in c.iter_jobs(dataset_id=ds, status="succeeded")], [job["id"]])
        self.assertEqual(c.list_jobs(dataset_id=ds, limit=1)["items"][0]["id"], job["id"])
        self.assertEqual(c.list_policies(dataset_id=ds)["items"][0]["id"], pid)

    def test_a_cancelled_job_raises_job_failed_when_waited_for(self):
        c = client()
        ds = c.create_dataset("py-cancel", preset="bubblesort")["id"]
        c.upload_traces(ds, demos(5, seed=6, annotated=False))
        long = c.create_job(ds, "bc-mlp", config={"steps": 10_000_000})
        queued = c.create_job(ds, "bc-mlp", config={"steps": 10})
        # The one worker is (or soon is) on the long job: the second one waits.
        self.assertEqual(c.cancel_job(queued["id"])["status"], "cancelled")
        c.cancel_job(long["id"])
        with self.assertRaises(JobFailed) as e:
            c.wait_job(long["id"], timeout=120)
        self.assertEqual(e.exception.job["status"], "cancelled")
        with self.assertRaises(Problem) as e:
            c.cancel_job(long["id"])
        self.assertEqual(e.exception.status, 409)


class Rollouts(unittest.TestCase):
    def test_a_policy_acts_alike_in_a_gymnasium_loop_over_sessions_and_over_act(self):
        c = client()
        pid = trained_hvil()["policy"]
        runs = {}
        for mode in ("session", "act"):
            with c.policy(pid, mode=mode) as policy:
                self.assertEqual(policy.actions, bs.ACTIONS)
                env = bs.BubbleSortEnv(max_steps=400)
                r = policy.run_episode(env, options={"values": [5, 2, 8, 1]})
                runs[mode] = r.actions
                self.assertTrue(r.terminated_by_policy or r.truncated)
        self.assertEqual(runs["session"], runs["act"])
        self.assertGreater(len(runs["act"]), 1)
        # The same by hand, with the recurrent state handed back.
        env = bs.BubbleSortEnv()
        obs, info = env.reset(options={"values": [5, 2, 8, 1]})
        first = c.act(pid, obs, task=info["task"])
        self.assertEqual(first["action"], runs["act"][0])
        obs, *_ = env.step(bs.ACTIONS.index(first["action"]))
        self.assertEqual(c.act(pid, obs, state=first["state"])["action"], runs["act"][1])

    def test_sessions_step_one_by_one_and_in_a_batch_each_item_on_its_own(self):
        c = client()
        pid = trained_hvil()["policy"]
        envs = [bs.BubbleSortEnv() for _ in range(2)]
        starts = [e.reset(options={"values": v}) for e, v in zip(envs, ([3, 1], [1, 2, 3]))]
        sids = [c.create_session(pid, info["task"])["id"] for _, info in starts]
        answers = c.batch_step([(s, o) for s, (o, _) in zip(sids, starts)] + [("nope", starts[0][0])])
        self.assertEqual([a["ok"] for a in answers], [True, True, False])
        self.assertEqual(answers[2]["error"]["status"], 404)
        self.assertIn(answers[0]["result"]["action"], bs.ACTIONS + [None])
        one = c.step(sids[0], envs[0].observation())
        self.assertIn("stack", one)
        # The compact form of the same observation, in a session at the same point: the same answer.
        twin = c.create_session(pid, starts[0][1]["task"])["id"]
        c.step(twin, starts[0][0], compact=True)
        self.assertEqual(c.step(twin, envs[0].observation(), compact=True), one)
        c.delete_session(twin)
        info = c.get_session(sids[0])
        self.assertEqual((info["steps"], info["policy_id"]), (2, pid))
        traj = hilt_client.Trajectory.from_json(c.trajectory(sids[0]))
        self.assertEqual(len(traj.steps), 2)
        self.assertEqual(traj.steps[0].decisions[0].depth, 0)
        self.assertEqual(traj.steps[0].decisions[0].procedure, "bubblesort")
        for s in sids:
            c.delete_session(s)
        with self.assertRaises(Problem) as e:
            c.step(sids[0], envs[0].observation())
        self.assertEqual(e.exception.status, 404)

    def test_evaluate_on_a_dataset_and_on_the_same_traces_given_agrees(self):
        c = client()
        shared = trained_hvil()
        traces = list(c.download_traces(shared["dataset"]))[:5]
        on_dataset = c.evaluate(shared["policy"], dataset_id=shared["dataset"], max_traces=5)
        given = c.evaluate(shared["policy"], traces=traces)
        self.assertEqual(on_dataset["traces"], 5)
        self.assertEqual(on_dataset["exact_match"], given["exact_match"])
        self.assertEqual(on_dataset["per_step_accuracy"], given["per_step_accuracy"])


class Tokens(unittest.TestCase):
    def test_tokens_are_made_with_a_scope_listed_without_secrets_and_revoked(self):
        c = client()
        made = c.create_token("read", name="py-reader")
        with c.with_token(made["token"]) as reader:
            self.assertIsInstance(reader.list_datasets()["items"], list)
            with self.assertRaises(Problem) as e:
                reader.create_dataset("py-nope", preset="bubblesort")
        self.assertEqual(e.exception.status, 403)
        listed = {t["id"]: t for t in c.list_tokens()}
        self.assertEqual(listed[made["id"]]["scope"], "read")
        self.assertNotIn("token", listed[made["id"]])
        c.revoke_token(made["id"])
        self.assertTrue({t["id"]: t for t in c.list_tokens()}[made["id"]]["revoked"])


class Interactive(unittest.TestCase):
    def test_a_client_side_hg_dagger_round_stores_feedback_costed_as_the_server_counts_it(self):
        c = client()
        shared = trained_hvil()
        ds = c.create_dataset("py-hg", preset="bubblesort")["id"]
        c.upload_traces(ds, demos(5, seed=3))
        teaching = bs.BubbleSortTeaching(seed=41)
        rounds = hilt_client.hg_dagger(
            c, teaching, dataset_id=ds, policy_id=shared["policy"], rounds=1, episodes=3,
            train={"steps": 60, "seed": 3}, preset="bubblesort",
        )
        (r,) = rounds
        self.assertEqual((r.round, r.rollouts, r.rolled_out), (1, 3, shared["policy"]))
        self.assertNotEqual(r.policy_id, shared["policy"])
        self.assertEqual(r.cost.full_inspections, 3)
        summary = c.dataset_feedback(ds)
        self.assertEqual(hilt_client.Cost.from_summary(summary["cost"]), r.cost)
        self.assertEqual(summary["labels"], r.cost.labels)
        self.assertEqual(summary["inspections"], r.cost.inspections)
        self.assertEqual([x["round"] for x in summary["rounds"]], [1])
        self.assertEqual(c.get_job(r.job_id)["warm_start"], {"policy_id": shared["policy"]})

    def test_client_side_dagger_labels_every_decision_and_retrains_round_after_round(self):
        c = client()
        shared = trained_hvil()
        ds = c.create_dataset("py-dagger", preset="bubblesort")["id"]
        c.upload_traces(ds, demos(5, seed=3))
        seen = []
        rounds = hilt_client.dagger(
            c, bs.BubbleSortTeaching(seed=42), dataset_id=ds, policy_id=shared["policy"],
            rounds=2, episodes=2, train={"steps": 40}, seed_for_round=lambda r: 100 + r,
            on_round=seen.append,
        )
        self.assertEqual(seen, rounds)
        self.assertEqual(rounds[1].rolled_out, rounds[0].policy_id)
        self.assertEqual(c.get_job(rounds[1].job_id)["config"]["seed"], 102)
        summary = c.dataset_feedback(ds)
        self.assertEqual(set(k for k, v in summary["count"].items() if v), {"full_labels"})
        self.assertEqual(summary["cost"]["full_labels"], sum(r.cost.full_labels for r in rounds))
        self.assertEqual([x["round"] for x in summary["rounds"]], [1, 2])

    def test_h_bc_rounds_upload_annotated_demos_counted_as_labels_and_retrain(self):
        c = client()
        shared = trained_hvil()
        ds = c.create_dataset("py-hbc", preset="bubblesort")["id"]
        (r,) = hilt_client.h_bc(
            c, bs.BubbleSortTeaching(seed=43), dataset_id=ds, policy_id=shared["policy"],
            procedures=bs.PROCEDURES, episodes=2, train={"steps": 20}, preset="bubblesort",
        )
        self.assertEqual((r.demos, r.rollouts), (2, 0))
        downloaded = list(c.download_traces(ds))
        self.assertEqual(len(downloaded), 2)
        self.assertEqual(r.cost.labels, sum(len(d) for t in downloaded for d in t["annotation"]))
        self.assertEqual(c.dataset_feedback(ds)["labels"], 0)  # demos are not feedback
        self.assertEqual(c.get_job(r.job_id)["warm_start"], {"policy_id": shared["policy"]})

    def test_a_custom_teacher_that_says_nothing_is_ever_right_gets_the_refusal_it_earns(self):
        # A teacher labelling with a callee the frame cannot call: the server refuses the
        # feedback naming the label, and the driver raises it.
        class Wrong(hilt_client.TeacherBase):
            def label(self, trajectory, at):
                return "no-such-callee"

            def inspect_episode(self, trajectory):
                return False

            def inspect_segment(self, trajectory, segment):
                return False

        class Teaching(bs.BubbleSortTeaching):
            def instance(self):
                inst = super().instance()
                inst.teacher = Wrong()
                return inst

        c = client()
        shared = trained_hvil()
        ds = c.create_dataset("py-wrong", preset="bubblesort")["id"]
        with self.assertRaises(Problem) as e:
            hilt_client.dagger(c, Teaching(seed=1), dataset_id=ds, policy_id=shared["policy"],
                               episodes=1, train={"steps": 10})
        self.assertEqual(e.exception.status, 422)
        self.assertEqual(e.exception.pointer, "/labels/0/choice")

    def test_feedback_waits_for_a_finished_rollout_and_identical_feedback_is_stored_once(self):
        c = client()
        shared = trained_hvil()
        ds = c.create_dataset("py-once", preset="bubblesort")["id"]
        env = bs.BubbleSortEnv()
        obs, info = env.reset(options={"values": [3, 1, 2]})
        sid = c.create_session(shared["policy"], info["task"])["id"]
        c.step(sid, obs)
        inspection = dict(dataset_id=ds, kind="full_inspection", passed=False, round=4)
        with self.assertRaises(Problem) as e:
            c.post_feedback(sid, **inspection)
        self.assertEqual(e.exception.status, 409)
        self.assertIn("finish", e.exception.detail)
        traj = c.finish_session(sid)
        self.assertEqual((traj["done"], traj["terminated"], len(traj["steps"])), (True, False, 1))
        first = c.post_feedback(sid, **inspection)
        again = c.post_feedback(sid, **inspection)
        self.assertEqual(again, first)
        other = c.post_feedback(sid, **dict(inspection, round=5))
        self.assertNotEqual(other["id"], first["id"])
        self.assertEqual(c.dataset_feedback(ds)["count"]["full_inspection"], 2)
        c.delete_session(sid)

    def test_an_alias_follows_each_round_and_serves_sessions_act_and_evaluation(self):
        c = client()
        shared = trained_hvil()
        ds = c.create_dataset("py-alias", preset="bubblesort")["id"]
        c.upload_traces(ds, demos(5, seed=3))
        first = c.train(ds, "hvil", preset="bubblesort", config={"steps": 40, "seed": 2})
        created = c.move_alias(ds, "production", first["policy_id"])
        self.assertEqual((created["policy_id"], created["previous_policy_id"]),
                         (first["policy_id"], None))
        rounds = hilt_client.hg_dagger(
            c, bs.BubbleSortTeaching(seed=44), dataset_id=ds, policy_id=first["policy_id"],
            rounds=2, episodes=1, train={"steps": 30, "seed": 5}, preset="bubblesort",
            alias="production",
        )
        newest = rounds[-1].policy_id
        alias = c.get_alias(ds, "production")
        self.assertEqual((alias["policy_id"], alias["moves"]), (newest, 3))
        self.assertEqual(alias["previous_policy_id"], rounds[0].policy_id)
        history = c.alias_history(ds, "production")
        self.assertEqual([(m["from_policy_id"], m["to_policy_id"]) for m in history], [
            (rounds[0].policy_id, newest),
            (first["policy_id"], rounds[0].policy_id),
            (None, first["policy_id"]),
        ])
        self.assertTrue(all(m["token_id"] and m["moved_at"] for m in history))
        self.assertEqual([a["name"] for a in c.list_aliases(ds)], ["production"])
        # Sessions, act and evaluation through the alias roll out its newest policy.
        env = bs.BubbleSortEnv()
        obs, info = env.reset(options={"values": [2, 1]})
        self.assertEqual(c.create_alias_session(ds, "production", info["task"])["policy_id"],
                         newest)
        started = c.act_alias(ds, "production", obs, task=info["task"])
        self.assertEqual(started["policy_id"], newest)
        self.assertEqual(started["action"], c.act(newest, obs, task=info["task"])["action"])
        evaluation = c.evaluate_alias(ds, "production", on_dataset=ds)
        self.assertEqual(evaluation["policy_id"], newest)
        # An episode begun before a move goes on with the policy it began on.
        c.move_alias(ds, "production", first["policy_id"])
        obs, *_ = env.step(bs.ACTIONS.index(started["action"]))
        self.assertEqual(c.act_alias(ds, "production", obs, state=started["state"])["policy_id"],
                         newest)
        # A policy of another dataset's lineage is refused, naming the field.
        with self.assertRaises(Problem) as e:
            c.move_alias(ds, "production", shared["policy"])
        self.assertEqual((e.exception.status, e.exception.pointer), (422, "/policy_id"))
        with self.assertRaises(Problem) as e:
            c.get_alias(ds, "staging")
        self.assertEqual(e.exception.status, 404)

    def test_the_python_teacher_makes_the_traces_hilt_gen_makes(self):
        out = subprocess.run(
            [hilt_bin(), "gen", "bubblesort", "--traces", "30", "--seed", "4"],
            check=True, capture_output=True, text=True,
        ).stdout
        for line in out.splitlines():
            rust = json.loads(line)
            py = bs.demonstrate(bs.values_from_trace(rust))
            self.assertEqual([s["action"] for s in py["steps"]], [s["action"] for s in rust["steps"]])
            self.assertEqual(py["annotation"], rust["annotation"])
            self.assertEqual([s["observation"] for s in py["steps"]], [s["observation"] for s in rust["steps"]])


class Threads(unittest.TestCase):
    def test_one_client_serves_several_threads_each_on_its_own_connection(self):
        c = client()
        errors: List[BaseException] = []

        def work():
            try:
                for _ in range(20):
                    c.healthz()
            except BaseException as e:  # pragma: no cover - reported below
                errors.append(e)

        ts = [threading.Thread(target=work) for _ in range(4)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        self.assertEqual(errors, [])


if __name__ == "__main__":
    unittest.main()
