"""Dataset import over REST against a real service: uploads and server paths, every bad
dataset refused with its problems, path traversal refused, delete guarded by active jobs;
a job's logs exported to a dataset (round trip) and used to warm-start another job."""

from __future__ import annotations

import io
import json
import shutil
import tarfile
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from demos.dataset import ACTION, DONE, REWARD, STATE, SUCCESS, lerobot_features
from robot_io.tasks import get_task, make_env
from tests.demos.test_dataset import _good_frame, _write
from tests.service.test_api import TINY, submit, wait_job

SPEC = get_task("lift")


def lerobot_made(root: Path, episodes: int = 3) -> Path:
    """Expert episodes written with lerobot's own API (not our recorder)."""
    from demos.experts import LiftExpert

    ds = LeRobotDataset.create("someone/lift", fps=20, features=lerobot_features(SPEC),
                               root=root, use_videos=False)  # fmt: skip
    env, expert = make_env("lift"), LiftExpert(SPEC)
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=100 + k), expert.reset()
            while True:
                a = expert.act(obs)
                r = env.step(a)
                ds.add_frame({STATE: obs, ACTION: a, REWARD: np.array([r.reward], np.float32),
                              DONE: np.array([r.terminated or r.truncated]),
                              SUCCESS: np.array([r.success]), "task": "lift the cube"})  # fmt: skip
                obs = r.obs
                if r.terminated or r.truncated:
                    break
            ds.save_episode()
    finally:
        ds.finalize()
        env.close()
    return root


def tar_of(root: Path, arcname: str | None = None) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as t:
        t.add(root, arcname=arcname or root.name)
    return buf.getvalue()


def upload(c, data: bytes, name="ds.tar.gz", **form):
    return c.post("/v1/datasets/upload", data={"task": "lift", **form},
                  files={"file": (name, data)}, timeout=300)  # fmt: skip


def problems(r) -> list[str]:
    assert r.status_code == 422, r.text
    (item,) = r.json()["detail"]  # pydantic's 422 shape, the problems in its ctx
    return item["ctx"]["problems"]


def test_imports_are_validated_and_nothing_bad_is_kept(service, tmp_path, lift_demos):
    good = _good_frame(SPEC)
    bad = {}
    feats = lerobot_features(SPEC)
    feats[STATE] = {"dtype": "float32", "shape": (40,), "names": None}
    bad["shape"] = _write(tmp_path / "shape", feats,
                          lambda t: {**good(t), STATE: np.zeros(40, np.float32)})  # fmt: skip
    feats = lerobot_features(SPEC)
    feats.pop(REWARD), feats.pop(SUCCESS)
    bad["missing"] = _write(tmp_path / "missing", feats,
                            lambda t: {k: v for k, v in good(t).items() if k not in (REWARD, SUCCESS)})  # fmt: skip
    bad["nan"] = _write(tmp_path / "nan", lerobot_features(SPEC),
                        lambda t: {**good(t), ACTION: np.full(7, np.nan, np.float32)})  # fmt: skip
    cut = tmp_path / "cut"
    shutil.copytree(lift_demos, cut)
    f = next((cut / "data").glob("**/*.parquet"))
    f.write_bytes(f.read_bytes()[:-200])
    with service.client() as c:
        ds = upload(c, tar_of(lerobot_made(tmp_path / "theirs")), name="theirs.tar.gz")
        assert ds.status_code == 201, ds.text
        ds = ds.json()
        assert ds["name"] == "theirs" and ds["stats"]["episodes"] == 3
        assert ds["stats"]["success_rate"] == 1.0 and ds["stats"]["fps"] == 20
        stored = Path(ds["path"])
        assert stored.is_relative_to((service.data_dir / "datasets").resolve())

        def refused(path):
            return problems(c.post("/v1/datasets", json={"path": str(path), "task": "lift"}))

        assert any("'observation.state' has 40 values" in p for p in refused(bad["shape"]))
        assert any("'next.reward' is missing" in p for p in refused(bad["missing"]))
        assert any("'action' has NaN" in p for p in refused(bad["nan"]))
        assert any("unreadable parquet" in p for p in refused(cut))
        assert any("unreadable parquet" in p for p in problems(upload(c, tar_of(cut))))

        evil = io.BytesIO()
        with tarfile.open(fileobj=evil, mode="w") as t:
            data = b"x"
            info = tarfile.TarInfo("../../escaped.txt")
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))
        r = upload(c, evil.getvalue())
        assert r.status_code == 422 and "points outside" in r.text, r.text
        r = upload(c, b"not an archive at all")
        assert r.status_code == 422 and "neither a tar nor a zip" in r.text
        assert [d["id"] for d in c.get("/v1/datasets").json()] == [ds["id"]]
    kept = sorted(p.name for p in (service.data_dir / "datasets").iterdir())
    assert kept == [ds["id"]]  # nothing half-imported
    assert not any((service.data_dir / "uploads").iterdir())
    assert not (service.data_dir.parent / "escaped.txt").exists()
    assert not (service.data_dir / "escaped.txt").exists()


def test_export_round_trip_warm_start_and_guarded_delete(service, tmp_path):
    from demos.export import read_log_transitions

    with service.client() as c:
        # a dataset made with lerobot's own API seeds the first job
        ds = upload(c, tar_of(lerobot_made(tmp_path / "theirs", episodes=2))).json()
        job = submit(c, ds["id"], 120)
        r = c.delete(f"/v1/datasets/{ds['id']}")
        assert r.status_code == 409 and job["id"] in r.text
        done = wait_job(c, job["id"], {"succeeded", "failed"})
        assert done["state"] == "succeeded", done

        # export -> import keeps every frame, values included
        r = c.post(f"/v1/jobs/{job['id']}/export", json={"name": "from job"}, timeout=300)
        assert r.status_code == 201, r.text
        exported = r.json()
        assert exported["stats"]["frames"] == 120
        logs = sorted((service.data_dir / "jobs" / job["id"] / "logs").glob("*.mcap"))
        tr = read_log_transitions(logs)
        back = LeRobotDataset("local/x", root=exported["path"])
        table = back.hf_dataset.data.table
        obs = np.asarray(table.column(STATE).combine_chunks().flatten()).reshape(-1, SPEC.obs_dim)
        act = np.asarray(table.column(ACTION).combine_chunks().flatten()).reshape(-1, 7)
        np.testing.assert_array_equal(obs, tr.obs)
        np.testing.assert_array_equal(act, tr.action)
        r = c.post(f"/v1/jobs/{job['id']}/export", json={"only": "interventions"})
        assert r.status_code == 409 and "no interventions" in r.text

        # a later job warm-starts from the first job's log
        spec = {**TINY, "datasets": [exported["id"]], "steps": 40, "warm_start": [job["id"]]}
        second = c.post("/v1/jobs", json=spec).json()
        assert c.post("/v1/jobs", json={**spec, "warm_start": ["nope"]}).status_code == 404
        done2 = wait_job(c, second["id"], {"succeeded", "failed"})
        assert done2["state"] == "succeeded", done2
        summary = json.loads(
            (service.data_dir / "jobs" / second["id"] / "summary.json").read_text()
        )
        assert summary["heartbeats"]["learner/0"]["counters"]["warm_start"] == 120

        assert c.delete(f"/v1/datasets/{exported['id']}").status_code == 204
        assert c.get(f"/v1/datasets/{exported['id']}").status_code == 404
        assert not Path(exported["path"]).exists()
