"""The capture service's parts on their own: the job state machine, the job queue
with a real journal, the device owner with the emulator, and the re-open policy."""

from __future__ import annotations

import io
import json
import threading

import pytest

import mpitof
from mpitof.config import Config
from mpitof.daemon import jobstate, metrics
from mpitof.daemon.device import DeviceOwner, reopen_policy
from mpitof.daemon.jobqueue import JobQueue
from mpitof.daemon.jobs import Job, Run
from mpitof.daemon.logs import setup_logging
from mpitof.daemon.models import SweepRequest
from mpitof.daemon.plans import resolve_plan
from mpitof.daemon.state import Journal
from mpitof.errors import DaemonError, DeviceError
from mpitof.retry import Backoff

URL = "emulator://paper?seed=3&width=80&height=60"


def make_job(tmp_path, job_id: int = 1, **request) -> Job:
    request.setdefault("solve", False)
    plan, _ = resolve_plan(SweepRequest(frequencies="3", **request), config=Config(), data_root=tmp_path, device={})
    return Job(id=job_id, plan=plan, label=None, submitted_time=0.0)


def started_run(tmp_path, job: Job, *, file: bool = True) -> Run:
    path = tmp_path / f"sweep-{job.id}-{len(job.runs) + 1}.h5"
    if file:
        path.write_bytes(b"frames")
    run = Run(number=job.runs_done + 1, path=path, frames_total=len(job.plan.frequency_index))
    job.add_run(run)
    jobstate.begin_attempt(job, run)
    return run


def end(job, run, outcome, *, stopping=False, on_disk=0, resume_attempts=3):
    return jobstate.end_attempt(
        job, run, outcome, f"{outcome}!", on_disk, stopping=stopping, resume_attempts=resume_attempts
    )


# --------------------------------------------------------------------------- job state machine


def test_a_complete_sweep_queues_the_next_repetition_and_the_solve(tmp_path):
    job = make_job(tmp_path, repeat=2, solve=True, max_components=1)
    run = started_run(tmp_path, job)
    assert (run.state, run.attempts) == ("capturing", 1)
    step = end(job, run, "complete")
    assert step == jobstate.Step(requeue="back", solve=True, sweep_result="complete")
    assert (run.state, run.frames_done, run.solve.state, job.state, job.runs_done) == ("complete", 3, "pending", "queued", 1)
    step = end(job, started_run(tmp_path, job), "complete")
    assert step.requeue is None and job.state == "done" and job.final


def test_device_errors_retry_at_the_head_until_resume_attempts_without_a_frame(tmp_path):
    job = make_job(tmp_path)
    run = started_run(tmp_path, job)
    for attempt in (1, 2):
        assert end(job, run, "device") == jobstate.Step(requeue="front")
        assert (run.state, run.needs_resume, run.stalled_attempts, job.state) == ("pending", True, attempt, "queued")
        jobstate.begin_attempt(job, run)
    step = end(job, run, "device")
    assert step == jobstate.Step(sweep_result="failed")
    assert (job.state, job.failure, run.state) == ("failed", "device", "failed")
    assert "3 device errors in a row" in job.error


def test_a_new_frame_resets_the_stalled_count(tmp_path):
    job = make_job(tmp_path)
    run = started_run(tmp_path, job)
    end(job, run, "device")
    on_disk = jobstate.begin_attempt(job, run)
    run.frames_done = on_disk + 1
    end(job, run, "device", on_disk=on_disk)
    assert run.stalled_attempts == 0


def test_a_storage_error_pauses_and_holds_the_job_at_the_head(tmp_path):
    job = make_job(tmp_path)
    run = started_run(tmp_path, job)
    step = end(job, run, "storage")
    assert step == jobstate.Step(requeue="front", pause_reason="storage error: storage!")
    assert (run.needs_resume, run.detach, run.state, job.state) == (True, True, "pending", "queued")
    without_file = make_job(tmp_path, 2)
    step = end(without_file, started_run(tmp_path, without_file, file=False), "storage", stopping=True)
    assert step.requeue is None and step.pause_reason and "next start" in without_file.error


def test_a_stop_holds_the_job_and_a_cancel_ends_it(tmp_path):
    held = make_job(tmp_path)
    run = started_run(tmp_path, held)
    assert end(held, run, "interrupted") == jobstate.Step(sweep_result="aborted")
    assert (held.state, run.state, run.needs_resume) == ("queued", "pending", True)
    cancelled = make_job(tmp_path, 2)
    cancelled.cancel_requested = True
    run = started_run(tmp_path, cancelled)
    assert end(cancelled, run, "interrupted") == jobstate.Step(sweep_result="aborted")
    assert (cancelled.state, run.state, cancelled.runs_done) == ("cancelled", "aborted", 1)


def test_a_refused_plan_fails_without_a_sweep(tmp_path):
    job = make_job(tmp_path)
    assert end(job, None, "refused") == jobstate.Step()
    assert (job.state, job.failure, job.error) == ("failed", "plan", "refused!")
    with pytest.raises(ValueError, match="unknown outcome"):
        end(make_job(tmp_path, 2), None, "lost")


# --------------------------------------------------------------------------- the queue


@pytest.fixture
def queue(tmp_path):
    journal = Journal(tmp_path / ".mpitof")
    journal.load()
    journal.start()
    q = JobQueue(
        threading.RLock(), journal=journal, settings=Config().daemon, data_root=tmp_path,
        reserved=(journal.directory,), counters=metrics.Counters(), stopping=threading.Event(),
    )
    yield q
    journal.close()


def accept(queue, tmp_path, **request):
    job = make_job(tmp_path, **request)
    accepted, ticket = queue.accept(job.plan, None, None)
    queue.wait_accepted(accepted, ticket)
    return accepted


def test_the_queue_runs_jobs_in_order_and_journals_them(queue, tmp_path):
    first, second = accept(queue, tmp_path), accept(queue, tmp_path, output="b.h5")
    with pytest.raises(DaemonError) as err:
        accept(queue, tmp_path, output="b.h5")
    assert err.value.code == "exists"
    assert queue.depth == 2 and queue.counters.submitted == 2
    assert queue.next_job() is first and queue.current is first and first.state == "capturing"
    stop = queue.arm(first)
    assert not stop.is_set()
    run = queue.add_run(first, tmp_path / "a.h5")
    queue.begin_attempt(first, run)
    handed = []
    queue.end_attempt(first, run, "complete", None, 0, hand_off=lambda job, run: handed.append(job.id))
    assert handed == [] and first.state == "done" and queue.current is None
    assert queue.next_job() is second
    queue._journal.wait(queue.journal_job(second))
    records = queue._journal.load()
    assert records[first.id]["state"] == "done" and records[second.id]["state"] == "capturing"


def test_pause_and_cancel(queue, tmp_path):
    job = accept(queue, tmp_path)
    queue.durable(queue.pause(), "paused")
    assert queue.pause() == 0 and queue.status().paused
    assert queue.next_job() is None
    info, ticket = queue.cancel(job.id)
    queue.durable(ticket, "cancelled")
    assert info.state == "cancelled" and queue.depth == 0
    with pytest.raises(DaemonError) as err:
        queue.cancel(job.id)
    assert err.value.status_code == 409
    queue.durable(queue.resume(), "runs")
    assert not queue.status().paused
    assert queue._journal.load() and queue._journal.queue_record == {"paused": False, "reason": None}


def test_a_storage_outcome_pauses_the_queue(queue, tmp_path):
    job = accept(queue, tmp_path)
    assert queue.next_job() is job
    queue.arm(job)
    step = queue.end_attempt(job, None, "storage", "disk full", 0, hand_off=lambda job, run: None)
    assert step.pause_reason == "storage error: disk full"
    assert queue.paused and queue.depth == 1 and queue.counters.storage_errors == 1


# --------------------------------------------------------------------------- the device


def test_the_reopen_policy_doubles_up_to_its_cap():
    settings = Config().daemon.model_copy(update={"reopen_backoff_s": 0.5, "reopen_max_backoff_s": 3.0})
    policy = reopen_policy(settings)
    delays = policy.delays()
    assert [next(delays) for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0] and policy.timeout_s is None
    # A first pause above the cap is honoured once, then the cap holds (as before the policy).
    low = reopen_policy(settings.model_copy(update={"reopen_backoff_s": 5.0})).delays()
    assert [next(low) for _ in range(3)] == [5.0, 3.0, 3.0]


#: No wait between attempts: the tests do not sleep.
AT_ONCE = Backoff(0.0)


def owner(factory, stopping=None, policy=AT_ONCE):
    return DeviceOwner(
        threading.RLock(), open_camera=factory, url=URL, policy=policy, counters=metrics.Counters(),
        stopping=stopping or threading.Event(),
    )


def test_the_device_is_waited_for_then_opened_and_its_counters_carried_over():
    stream = io.StringIO()
    setup_logging(stream=stream)
    failures = [DeviceError("no board yet"), DeviceError("still none")]

    def factory():
        if failures:
            raise failures.pop(0)
        return mpitof.open_camera(URL)

    device = owner(factory)
    assert device.open() and device.connected and device.error == "still none"
    assert device.snapshot()["serial_number"] == device.camera.info.serial_number
    device.camera.capture_frame(1)
    device.note_stats(device.camera)
    first = device.driver_totals()
    assert sum(first.values()) > 0
    device.failed("link lost")
    device.close()
    assert not device.connected and device.driver_totals() == first
    assert device.open() and device.counters.device_reopens == 1 and device.counters.device_errors == 1
    assert device.status().error == "link lost" and device.status().reopens == 1
    device.close()
    lines = [json.loads(line) for line in stream.getvalue().splitlines()]
    waits = [line for line in lines if line["event"] == "device_unavailable"]
    assert [w["error"] for w in waits] == ["no board yet", "still none"] and all("retry_in_s" in w for w in waits)


def test_a_stop_ends_the_wait_for_the_device_at_once():
    stopping = threading.Event()

    def factory():
        stopping.set()  # the daemon stops while the device is away
        raise DeviceError("no board")

    device = owner(factory, stopping, policy=Backoff(3600.0))
    assert device.open() is False and not device.connected and device.error == "no board"
    assert owner(factory, stopping).open() is False
