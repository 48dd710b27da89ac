"""Executors: serial, thread, process and Ray give the same results; bounded concurrency
against a server backend; the executor section's validation.

Ray starts once for the module (a local Ray on 2 CPUs) after the first test has checked that
``run_tasks`` starts and stops a Ray of its own when none is running.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pandas as pd
import pytest

from vlmmpc.config import ConfigError, load_config
from vlmmpc.executors import TaskError, ray_task_cpus, run_tasks
from vlmmpc.experiment import RunConfig, executor_plan, executor_slots, run_experiment

pytestmark = pytest.mark.filterwarnings("ignore:.*CAM_FRONT files are missing")

SCENES4 = ["scene-0061", "scene-0103", "scene-0553", "scene-0655"]
#: columns that measure the machine, not the closed loop
TIMING = ["wall_s", "solve_ms_median", "latency_mean_s"]


def _square(x: int) -> int:
    if x == 3:
        raise ValueError("three is not allowed")
    return x * x


def _die(x: int) -> int:
    if x == 1:
        os._exit(3)  # a worker that crashes (as in native code or the OOM killer)
    return x


def _ray_by_value():
    """Ray workers do not have tests/ on sys.path: ship this module's functions by value."""
    from ray import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])


def _collect(it) -> dict[int, object]:
    out = {}
    for i, r in it:
        assert i not in out
        out[i] = r
    return out


def _check_squares(res: dict[int, object]) -> None:
    assert sorted(res) == list(range(6))
    assert {i: r for i, r in res.items() if i != 3} == {0: 0, 1: 1, 2: 4, 4: 16, 5: 25}
    err = res[3]
    assert isinstance(err, TaskError) and err.message == "ValueError: three is not allowed"
    assert "_square" in err.traceback


# --- run_tasks --------------------------------------------------------------------------------


def test_ray_executor_starts_and_stops_its_own_ray():
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        pytest.skip("Ray already running in this process")
    _ray_by_value()
    _check_squares(_collect(run_tasks(_square, list(range(6)), kind="ray", workers=2)))
    assert not ray.is_initialized()  # started by run_tasks, so shut down by it


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
    _ray_by_value()
    yield ray
    if started:
        ray.shutdown()


@pytest.mark.parametrize("kind", ["serial", "thread", "process"])
def test_run_tasks_gives_every_result_and_reports_the_task_that_raised(kind):
    _check_squares(_collect(run_tasks(_square, list(range(6)), kind=kind, workers=2)))


def test_run_tasks_on_ray_leaves_a_running_ray_running(ray_local):
    _check_squares(_collect(run_tasks(_square, list(range(6)), kind="ray", workers=2, tasks_per_worker=3)))
    assert ray_local.is_initialized()


def test_a_crashed_ray_worker_is_a_task_error_and_the_other_tasks_finish(ray_local):
    res = _collect(run_tasks(_die, [0, 1, 2], kind="ray", workers=2))
    assert res[0] == 0 and res[2] == 2
    assert isinstance(res[1], TaskError) and "worker running this task died" in res[1].message
    assert "executor.kind=serial" in res[1].message


def test_run_tasks_refuses_bad_arguments_before_running_anything(monkeypatch):
    with pytest.raises(ValueError, match="unknown executor 'dask'"):
        run_tasks(_square, [1], kind="dask")
    with pytest.raises(ValueError, match="address is for the ray executor only"):
        run_tasks(_square, [1], kind="process", workers=2, address="auto")
    import vlmmpc.executors as X

    monkeypatch.setattr(X, "ray_available", lambda: False)
    with pytest.raises(RuntimeError, match=r"pip install 'vlmmpc\[ray\]'"):
        run_tasks(_square, [1], kind="ray", workers=2)


def test_ray_task_cpu_share_fits_the_tasks_on_one_cpu():
    for n in range(1, 13):
        share = ray_task_cpus(n)
        assert n * share <= 1.0 and (n + 1) * share > 1.0 and round(share * 1e4) == share * 1e4


# --- run_experiment on every executor ---------------------------------------------------------


@pytest.fixture(scope="module")
def synth5(tmp_path_factory):
    """Five synthetic scenes without camera images (nothing here looks at them)."""
    from vlmmpc.data.synthetic import generate

    root = tmp_path_factory.mktemp("synth5")
    generate(root, n_scenes=5, seed=0, images=False)
    return root


def _cfg(root, **executor) -> RunConfig:
    return RunConfig.model_validate({
        "scenes": {"dataroot": str(root), "names": SCENES4},
        "controllers": [{"name": "real_world"}, {"name": "mpc"}],
        "mpc": {"backend": "qpoases"}, "executor": executor})


def _metrics(out) -> pd.DataFrame:
    df = pd.read_csv(out / "metrics.csv")
    return df.drop(columns=[c for c in TIMING if c in df.columns])


def test_serial_process_and_ray_runs_give_identical_results(synth5, tmp_path, ray_local):
    runs = {"serial": {"kind": "serial"}, "process": {"kind": "process", "workers": 2},
            "ray": {"kind": "ray", "workers": 2}}
    for name, ex in runs.items():
        run_experiment(_cfg(synth5, **ex), tmp_path / name)
    ref = _metrics(tmp_path / "serial")
    assert len(ref) == 8 and set(ref.controller) == {"real_world", "mpc"}
    for name in ("process", "ray"):
        pd.testing.assert_frame_equal(_metrics(tmp_path / name), ref)
        for p in sorted((tmp_path / "serial" / "trajectories").glob("*.parquet")):
            a = pd.read_parquet(p).drop(columns=["solve_time_ms"], errors="ignore")
            b = pd.read_parquet(tmp_path / name / "trajectories" / p.name).drop(columns=["solve_time_ms"],
                                                                                 errors="ignore")
            pd.testing.assert_frame_equal(a, b, check_exact=True)
        man = json.loads((tmp_path / name / "manifest.json").read_text())
        assert man["executor"]["kind"] == name and man["executor"]["slots"] == 2
    # the executor is not part of the config hash: a run directory is shared across executors
    before = (tmp_path / "serial" / "results").stat().st_mtime_ns
    run_experiment(_cfg(synth5, kind="ray", workers=2), tmp_path / "serial")
    assert (tmp_path / "serial" / "results").stat().st_mtime_ns == before  # all resumed, none redone
    man = json.loads((tmp_path / "serial" / "manifest.json").read_text())
    assert man["executor"]["kind"] == "ray" and man["status"] == "complete"


# --- bounded concurrency against a server -----------------------------------------------------

GOOD = '{"N": 10, "Q": 1, "R": 1.5, "Q_h": 2.0, "v_d": 5.0, "h_d": 2.5}'


class _SlowHandler(BaseHTTPRequestHandler):
    def log_message(self, *args):
        pass

    def do_POST(self):  # noqa: N802 - http.server API
        srv = self.server
        body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))))
        with srv.lock:
            srv.in_flight += 1
            srv.max_in_flight = max(srv.max_in_flight, srv.in_flight)
            srv.n_requests += 1
        try:
            time.sleep(srv.sleep_s)
            out = {"id": "x", "model": body["model"],
                   "choices": [{"index": 0, "finish_reason": "stop",
                                "message": {"role": "assistant", "content": GOOD}}],
                   "usage": {"prompt_tokens": 100, "completion_tokens": 20, "total_tokens": 120}}
            data = json.dumps(out).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
        finally:
            with srv.lock:
                srv.in_flight -= 1


@pytest.fixture()
def slow_server():
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _SlowHandler)
    httpd.daemon_threads, httpd.block_on_close = True, False
    httpd.lock, httpd.in_flight, httpd.max_in_flight, httpd.n_requests = threading.Lock(), 0, 0, 0
    httpd.sleep_s = 0.3
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    yield httpd
    httpd.shutdown()
    httpd.server_close()
    thread.join(timeout=5)


def _vlm_cfg(root, url, backend="openai", **executor) -> RunConfig:
    return RunConfig.model_validate({
        "scenes": {"dataroot": str(root), "names": SCENES4 + ["scene-0757"]},
        "controllers": [{"name": "vlm_mpc"}], "mpc": {"backend": "qpoases"},
        "sim": {"latency": "fixed", "fixed_latency": 1.0},  # answers take effect at fixed times
        "vlm": {"backend": backend, "base_url": url, "model": "fake", "cache": "none", "send_image": False},
        "environment": {"kind": "scene_tags"}, "executor": executor})


def test_a_serial_run_keeps_concurrency_requests_in_flight_and_never_more(synth5, tmp_path, slow_server):
    url = f"http://127.0.0.1:{slow_server.server_address[1]}/v1"
    cfg = _vlm_cfg(synth5, url, kind="serial", concurrency=3)
    assert executor_plan(cfg).kind == "thread" and executor_slots(cfg) == 3
    stdout = os.fstat(1)
    df = run_experiment(cfg, tmp_path / "run")
    assert slow_server.max_in_flight == 3
    assert slow_server.n_requests >= 5 and len(df) == 10
    calls = pd.read_csv(tmp_path / "run" / "calls.csv")
    assert calls.valid.all() and len(calls) == slow_server.n_requests
    # the solvers' stdout silencing (fd 1, process-wide) survived the threads
    assert (os.fstat(1).st_dev, os.fstat(1).st_ino) == (stdout.st_dev, stdout.st_ino)
    # one scene at a time gives the same results
    slow_server.max_in_flight, slow_server.sleep_s = 0, 0.05
    one = _vlm_cfg(synth5, url, kind="serial", concurrency=1)
    assert executor_plan(one).kind == "serial"
    run_experiment(one, tmp_path / "one")
    assert slow_server.max_in_flight == 1
    pd.testing.assert_frame_equal(_metrics(tmp_path / "one"), _metrics(tmp_path / "run"))
    man = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert man["executor"] == {"configured": "serial", "kind": "thread", "workers": 3, "tasks_per_worker": 1,
                               "slots": 3, "address": None}


def test_slots_follow_the_backend_and_the_controllers(synth5):
    url = "http://127.0.0.1:9/v1"
    # an embedded model: one scene per worker, whatever the concurrency
    for ex, slots in (({"kind": "serial", "concurrency": 3}, 1), ({"kind": "process", "workers": 2}, 2),
                      ({"kind": "ray", "workers": 2, "concurrency": 8}, 2)):
        plan = executor_plan(_vlm_cfg(synth5, url, backend="llamacpp", **ex))
        assert plan.slots == slots and plan.tasks_per_worker == 1
        assert plan.kind == ("serial" if ex["kind"] == "serial" else ex["kind"])
    # a server: workers × concurrency
    assert executor_slots(_vlm_cfg(synth5, url, backend="ollama", kind="process", workers=2, concurrency=3)) == 6
    plan = executor_plan(_vlm_cfg(synth5, url, kind="ray", workers=2, concurrency=3))
    assert (plan.kind, plan.workers, plan.tasks_per_worker, plan.slots) == ("ray", 2, 3, 6)
    plan = executor_plan(_vlm_cfg(synth5, url, kind="ray", workers=2, concurrency=3, address="auto"))
    assert plan.address == "auto" and plan.slots is None  # the cluster's size decides
    # no upper layer: nothing waits on the server
    cfg = RunConfig.model_validate({"controllers": [{"name": "mpc"}], "vlm": {"backend": "openai"},
                                    "executor": {"kind": "process", "workers": 2, "concurrency": 5}})
    assert executor_slots(cfg) == 2


# --- config ------------------------------------------------------------------------------------


def test_address_is_refused_outside_the_ray_executor():
    with pytest.raises(ConfigError) as exc:
        load_config("configs/mpc.yaml", RunConfig, ["executor.kind=process", "executor.address=auto"])
    msg = str(exc.value)
    assert "executor" in msg and "address" in msg and "kind: ray" in msg
    cfg = load_config("configs/mpc.yaml", RunConfig, ["executor.kind=ray", "executor.address=auto"])
    assert cfg.executor.address == "auto"
    with pytest.raises(ConfigError, match="executor.concurrency"):
        load_config("configs/mpc.yaml", RunConfig, ["executor.concurrency=0"])
    with pytest.raises(ConfigError, match="executor.kind"):
        load_config("configs/mpc.yaml", RunConfig, ["executor.kind=thread"])  # internal only
    a = load_config("configs/mpc.yaml", RunConfig, ["executor.kind=ray", "executor.workers=8"])
    assert a.config_hash() == load_config("configs/mpc.yaml", RunConfig).config_hash()
