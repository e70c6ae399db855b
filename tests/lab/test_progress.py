"""What `lfi up` makes of the bus: the phase, the ETA, the table rebuilt from the learner's iteration lines, plain lines off a terminal."""

import io

from common.codec import MetricsMessage, ScheduleMessage, decode_metrics, encode_metrics
from services.lab.launcher.progress import PlainView, RunProgress, clock, headline, iteration_line
from services.learner.run import format_summary
from services.learner.service import iteration_values


def schedule(iteration, phase, minutes=1.0, continuous=False):
    return ScheduleMessage(iteration, phase, iteration if phase == "drive" else -1, minutes, "lbb" if phase == "drive" else "demo", 5, 5, 5, 100, continuous)


def actor(ident, iteration, phase, sim_time, done=False, steps=100, rate=50.0, takeovers=2):
    values = {
        "iteration": iteration,
        "phase": phase,
        "drive/steps": steps,
        "drive/sim_time": sim_time,
        "drive/steps_per_s": rate,
        "drive/takeovers": takeovers,
        "drive/done": int(done),
    }
    return decode_metrics(encode_metrics("actor", ident, values))  # as it arrives


def test_the_phase_follows_the_schedule_and_train_is_the_gap_after_every_actor_finished():
    p = RunProgress(iterations=3)
    assert p.phase == (None, "starting") and p.eta(0.0) is None
    p.on_schedule(schedule(0, "demonstrate"), now=100.0)
    p.on_metrics(actor("car-0", 0, "demonstrate", 30.0))
    p.on_metrics(actor("car-1", 0, "demonstrate", 60.0, done=True))
    assert p.phase == (0, "demonstrate")
    assert p.done_units() == 0.75  # half of car-0's minute, all of car-1's
    p.on_metrics(actor("car-0", 0, "demonstrate", 60.0, done=True))
    assert p.phase == (0, "train") and p.done_units() == 1.0
    p.on_schedule(schedule(0, "drive"), now=130.0)
    assert p.phase == (0, "drive") and p.done_units() == 2.0  # nobody has reported on the new phase yet
    for ident in ("car-0", "car-1"):
        p.on_metrics(actor(ident, 0, "drive", 60.0, done=True))
    assert p.phase == (1, "train") and p.done_units() == 3.0
    # 3 of 7 units (demonstrate, train, drive 0, then train + drive for 1 and 2) in 40 s: 4 more take 53 s
    assert round(p.eta(now=140.0), 1) == 53.3
    p.on_schedule(schedule(2, "drive"), now=150.0)
    for ident in ("car-0", "car-1"):
        p.on_metrics(actor(ident, 2, "drive", 60.0, done=True))
    assert p.phase == (2, "drive")  # the last drive is followed by no training, but by done
    p.on_schedule(schedule(3, "done", minutes=0.0), now=160.0)
    assert p.phase == (None, "done") and p.eta(now=170.0) == 0.0
    assert headline(p, now=175.0) == "done · 1:00 · ETA 0:00"  # the clock stops when the learner says done


def test_async_counts_iterations_by_the_learners_lines():
    p = RunProgress(iterations=3)
    p.on_schedule(schedule(0, "drive", continuous=True), now=0.0)
    assert p.phase == (0, "drive")
    p.on_metrics(MetricsMessage("learner", "main", {"iteration": 0, "iteration/iteration": 0}))
    assert p.phase == (1, "drive") and p.done_units() == 4.0


def test_the_table_rebuilt_from_the_bus_is_the_table_of_metrics_jsonl():
    line = {
        "iteration": 1, "policy_version": 1, "distance_without_intervention": 14.93, "time_without_intervention": 1.4999, "takeovers": 8,
        "frames_added": 92, "dataset_frames": 283, "losses": {"loss": 1.09961, "bc": 0.5}, "train_s": 11.2, "drive_s": 1.4, "actors": 2,
        "device": "cpu", "precision": "bf16", "threads": 2, "seed": 0,
    }  # fmt: skip
    published = iteration_values(line)  # what LearnerService._publish_iteration puts on learner/main/metrics
    p = RunProgress()
    p.on_metrics(decode_metrics(encode_metrics("learner", "main", published)))
    assert format_summary([p.lines[1]]) == format_summary([line])
    assert format_summary([p.lines[1]]).splitlines()[-1] == "trained on cpu in bf16, 2 torch threads, seed 0"
    no_training = iteration_line({"iteration": 0, **{f"iteration/{k}": v for k, v in line.items() if k not in ("losses", "train_s")}})
    assert format_summary([no_training]).splitlines()[1].split(" | ")[-3:] == ["   -", "      -", "      1"]


def test_off_a_terminal_one_plain_line_per_phase_change_and_the_viewer_address():
    p, out = RunProgress(iterations=2), io.StringIO()
    view = PlainView(p, out)
    p.on_schedule(schedule(0, "demonstrate"), now=0.0)
    for _ in range(3):
        view.update()
    p.on_metrics(MetricsMessage("monitor", "main", {"viewer/web": "http://127.0.0.1:9090/?url=x", "viewer/address": "x"}))
    p.on_metrics(actor("car-0", 0, "demonstrate", 60.0, done=True, rate=51.25, takeovers=3))
    view.update()
    view.update()
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("up: iter 0/1 demonstrate · ")
    assert lines[1] == "viewer: http://127.0.0.1:9090/?url=x"
    assert lines[2].startswith("up: iter 0/1 train · ") and lines[2].endswith("| last phase: car-0 51.2 steps/s, 3 takeovers")
    assert len(lines) == 3 and "\x1b" not in out.getvalue()


def test_headline_and_clock():
    p = RunProgress()
    p.on_schedule(schedule(4, "drive"), now=10.0)
    assert headline(p, now=75.0) == "iter 4 drive · 1:05 · ETA -"  # no iteration count (--connect): no ETA
    assert (clock(None), clock(59.6), clock(3725)) == ("-", "1:00", "1:02:05")


def test_a_phase_is_not_over_while_a_live_actor_has_not_finished_it():
    p = RunProgress(iterations=2)
    p.alive = {"car-0", "car-1"}
    p.on_schedule(schedule(0, "demonstrate", minutes=0.2), now=0.0)
    p.on_metrics(actor("car-0", 0, "demonstrate", 12.0, done=True))  # car-1 has said nothing yet
    assert p.phase == (0, "demonstrate") and p.done_units() == 1.0
    p.alive = {"car-0"}  # car-1 is gone: the learner drops it from the barrier too
    assert p.phase == (0, "train")
