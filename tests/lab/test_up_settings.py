"""The run's settings declared once: `lfi experiment`, `lfi learner` and `lfi up` (deploy/up.sh) offer
the same options with the same defaults, deploy/up.sh's; the backend's overseer profile; the names a
sweep gives them; and the plan `lfi up` starts from them."""

import dataclasses
import tomllib

import pytest
from typer.testing import CliRunner

from common.oversight import DelaySettings, overseer_profile
from common.settings import SettingsError, build, dump, leaf_named, leaves
from services.cli import app
from services.lab.launcher.up import SEED_SPREAD, UpSettings, config_path, learner_settings, plan, write_learner_config
from services.learner.settings import ExperimentSettings, LearnerServiceSettings

UP_SH_DEFAULTS = {
    "policy": "subgoal", "collect": "lbb", "k": 5, "iterations": 4, "minutes-per-iteration": 1.5, "bc-minutes": 3.0, "seed": 0,
    "backend": "highway", "truck-scenario": "mixed", "scenario": "highway", "traffic": None, "delay": 0.5, "jitter": 0.0,
    "m": 5, "m-post": None, "batch-size": 64, "lr": 3e-4, "bc-steps": 400, "train-steps": 250, "augment-pad": 0, "threads": 2,
    "dropout": 0.5, "runs-dir": "runs", "negatives": "near", "policy-hz": 5.0, "loss-log-every": 25, "record-steps": True,
    "device": "auto", "precision": "auto", "prefetch": None, "encoder": "small", "checkpoints-kept": 3, "train-epochs": 0.0, "steer-weight": 0.0,
    "command-balance": 0.5, "sample-weights": "uniform", "bank-episodes": 6, "bank-seconds": 120.0,
}  # fmt: skip
ONE_PROCESS_ONLY = {"loss-log-every", "record-steps", "policy-hz", "bank-episodes", "bank-seconds"}
"""Options of lfi experiment that the learner on the bus has no use for (the actors' step rate is their own): file settings there."""


def invoke(*args):
    return CliRunner().invoke(app, ["up", *args], env={"COLUMNS": "200", "NO_COLOR": "1"})


def flag(args: tuple, name: str) -> str:
    return args[args.index(name) + 1]


def defaults(cls) -> dict:
    return {leaf.flag: leaf.default for leaf in leaves(cls)}


def test_the_three_commands_share_one_declaration_with_deploy_up_sh_defaults():
    experiment, learner, up = defaults(ExperimentSettings), defaults(LearnerServiceSettings), defaults(UpSettings)
    assert {k: experiment[k] for k in UP_SH_DEFAULTS} == UP_SH_DEFAULTS
    assert len(experiment) == 39 and experiment.keys() - UP_SH_DEFAULTS.keys() == {"run"}
    shared = experiment.keys() - {"run"} - ONE_PROCESS_ONLY
    assert {k: learner[k] for k in shared} == {k: up[k] for k in shared} == {k: experiment[k] for k in shared}
    assert (experiment["run"], learner["run"], up["run"]) == (None, "default", None)
    # lfi up scores each version after the run, on a small bank of its own
    assert not ONE_PROCESS_ONLY & learner.keys() and ONE_PROCESS_ONLY & up.keys() == {"bank-episodes", "bank-seconds"}
    assert (up["bank-episodes"], up["bank-seconds"]) == (2, 60.0)
    ingest = {"max-segment-steps", "quota-window-s", "quota-segments", "quota-mb"}
    bus = {"connect", "listen", "zenoh-mode", "zenoh-config", "credentials"}
    learner_own = {"schedule", "min-actors", "phase-timeout", "phase-attempts", "publish-every", "publish-interval", "weights-bf16", "disk-full-wait"}
    assert learner.keys() - experiment.keys() == learner_own | bus | ingest
    launcher = {"actors", "port", "viewer", "connect", "id-prefix", "weights-key", "secrets", "insecure", "restarts", "restart-window"}
    assert (
        up.keys() - experiment.keys()
        == {"schedule", "phase-timeout", "phase-attempts", "publish-every", "publish-interval", "weights-bf16", "disk-full-wait"} | launcher | ingest
    )
    assert (up["actors"], up["port"], up["viewer"], up["schedule"]) == (2, 7447, "none", "sync")


def test_derived_settings_are_no_options():
    flags = defaults(LearnerServiceSettings)
    for derived in ("policy-hz", "mode", "n-commands", "frame-size", "hidden"):
        assert derived not in flags
    s = ExperimentSettings(seed=3, k=4).resolved()
    assert (s.learner.seed, s.learner.k, s.overseer.seed, s.backtrack.k, s.backtrack.mode) == (3, 4, 3, 4, "lbb")
    assert s.learner.model.n_commands == 3 and s.learner.model.policy == "subgoal"
    assert ExperimentSettings(backend="truck-sim").resolved().learner.model.n_commands == 4


def test_every_option_has_its_docstring_as_help():
    out = invoke("--help-all").output
    for leaf in leaves(UpSettings):
        assert f"--{leaf.flag}" in out and leaf.doc.split()[0] in out
    assert "sync|async" in out and "none|spawn|serve" in out and "[default: 1.5]" in out and "--config" in out


@pytest.mark.parametrize(
    ("flag_name", "typo", "choices"),
    [
        ("--policy", "subgoals", "'branched', 'subgoal'"),
        ("--backend", "trucksim", "'highway', 'truck-sim', 'truck'"),
        ("--viewer", "web", "'none', 'spawn', 'serve'"),
    ],
)
def test_a_typo_in_a_choice_exits_2_naming_the_choices_and_creates_nothing(tmp_path, flag_name, typo, choices):
    result = invoke(flag_name, typo, "--runs-dir", str(tmp_path / "runs"))
    assert result.exit_code == 2
    assert choices in result.output and repr(typo) in result.output
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--actors", "0"], "--actors must be at least 1"),
        (["--iterations", "0"], "iterations must be at least 1"),
        (["--bc-steps", "-1"], "cannot be negative"),
        (["--backend", "truck"], "a real truck joins with lfi actor --backend truck"),
        (["--connect", "tcp/127.0.0.1:7447"], "name it with --run"),
        (["--connect", "127.0.0.1:7447", "--run", "r1"], "not a Zenoh endpoint"),
        (["--connect", "tcp/127.0.0.1:7447", "--run", "r1", "--viewer", "serve"], "--viewer needs the monitor"),
        (["--run", "a/b"], "run 'a/b' is not"),
        (["--id-prefix", "host b"], "--id-prefix"),
    ],
)
def test_bad_settings_exit_2_before_anything_starts(tmp_path, args, says):
    result = invoke(*args, "--runs-dir", str(tmp_path / "runs"))
    assert result.exit_code == 2 and says in result.output
    assert not (tmp_path / "runs").exists()


def test_the_default_plan_is_a_whole_cluster_with_actors_car_0_and_car_1_seeded_as_ever():
    s = UpSettings(learner=LearnerServiceSettings(experiment=ExperimentSettings(run="r1"))).resolved()
    services = plan(s)
    assert [p.name for p in services] == ["router", "learner", "overseer", "monitor", "actor-0", "actor-1"]
    by_name = {p.name: p for p in services}
    assert by_name["router"].args == ("router", "--listen", "tcp/127.0.0.1:7447", "--secrets", "runs/r1/secrets") and by_name["router"].token is None
    assert by_name["learner"].args == ("learner", "--config", "runs/r1/config.toml", "--run", "r1", "--connect", "tcp/127.0.0.1:7447")
    # each service logs in as its own user (the learner by its config file's bus.credentials)
    assert learner_settings(s).bus.credentials == "runs/r1/secrets/users/learner.json"
    assert [flag(by_name[n].args, "--credentials") for n in ("overseer", "monitor", "actor-0", "actor-1")] == [
        f"runs/r1/secrets/users/{user}.json" for user in ("overseer", "monitor", "car-0", "car-1")
    ]
    insecure = plan(UpSettings(learner=LearnerServiceSettings(experiment=ExperimentSettings(run="r1"))).resolved().__class__(
        learner=s.learner, insecure=True).resolved())  # fmt: skip
    assert insecure[0].args[-1] == "--insecure" and not any("--credentials" in p.args for p in insecure)
    assert flag(by_name["overseer"].args, "--profile") == "car" and flag(by_name["overseer"].args, "--delay") == "0.5"
    assert [(p.token, flag(p.args, "--seed")) for p in services[4:]] == [(("actor", "car-0"), "0"), (("actor", "car-1"), "1")]
    assert all(flag(p.args, "--connect") == "tcp/127.0.0.1:7447" for p in services[1:])
    assert "--traffic" not in by_name["actor-0"].args  # the scenario's own, as ever
    assert flag(by_name["actor-0"].args, "--encoder") == "small"  # the learner's, so the weights fit
    assert flag(by_name["actor-1"].args, "--weights-key") == "runs/r1/signing/weights.pub"  # the run's own, made before anything starts


def test_the_learner_is_handed_its_settings_as_a_file_that_reads_back_equal(tmp_path):
    s = build(UpSettings, given={("learner", "experiment", "run"): "r1", ("learner", "experiment", "runs_dir"): str(tmp_path),
                                 ("actors",): 3, ("learner", "experiment", "learner", "bc_steps"): 7, ("learner", "schedule"): "async"}).resolved()  # fmt: skip
    path = write_learner_config(s)
    assert path == config_path(s) == tmp_path / "r1" / "config.toml"
    handed = build(LearnerServiceSettings, config=path)
    assert handed == learner_settings(s)
    assert (handed.min_actors, handed.bus.connect, handed.schedule, handed.experiment.learner.bc_steps) == (3, ["tcp/127.0.0.1:7447"], "async", 7)
    assert tomllib.loads(path.read_text())["experiment"]["run"] == "r1"


def test_a_truck_run_names_trucks_and_uses_the_truck_profile():
    experiment = ExperimentSettings(run="r1", backend="truck-sim", truck_scenario="path", seed=7)
    s = UpSettings(learner=LearnerServiceSettings(experiment=experiment)).resolved()
    services = {p.name: p for p in plan(s)}
    assert flag(services["overseer"].args, "--profile") == "truck"
    assert services["actor-1"].token == ("actor", "truck-1") and flag(services["actor-1"].args, "--seed") == "8"
    unnamed = UpSettings(learner=LearnerServiceSettings(experiment=ExperimentSettings(backend="truck-sim", truck_scenario="path")))
    assert unnamed.resolved().run.startswith("truck-path-subgoal-lbb-")


def test_connect_starts_only_actors_whose_ids_and_seeds_differ_between_hosts():
    def host(prefix=None):
        learner = LearnerServiceSettings(experiment=ExperimentSettings(run="r1", seed=5))
        return UpSettings(connect="tcp/10.0.0.1:7447", learner=learner, actors=3, id_prefix=prefix).resolved()

    plans = [plan(host(h)) for h in ("host-a", "host-b")]
    assert all([p.name for p in ps] == ["actor-0", "actor-1", "actor-2"] for ps in plans)
    ids = [p.token[1] for ps in plans for p in ps]
    seeds = [int(flag(p.args, "--seed")) for ps in plans for p in ps]
    assert ids == ["host-a-0", "host-a-1", "host-a-2", "host-b-0", "host-b-1", "host-b-2"]
    assert len(set(seeds)) == 6 and all(5 <= x < 5 + SEED_SPREAD for x in seeds)
    assert all(flag(p.args, "--connect") == "tcp/10.0.0.1:7447" and flag(p.args, "--run") == "r1" for ps in plans for p in ps)
    # the bundle made for this host carries the run's public key; --weights-key overrides it
    bundled = dataclasses.replace(host("host-b"), secrets="/b/r1-secrets")
    assert flag(plan(bundled)[0].args, "--weights-key") == "/b/r1-secrets/weights.pub"
    assert flag(plan(dataclasses.replace(bundled, weights_key="/k.pub"))[0].args, "--weights-key") == "/k.pub"
    # without --id-prefix, this host's name: two hosts differ by name
    default = host()
    assert default.id_prefix.endswith("-car") and len(default.id_prefix) > len("-car")


def test_the_backend_brings_its_overseer_profile_and_flags_and_files_still_override_it(tmp_path):
    truck = build(ExperimentSettings, given={("backend",): "truck-sim", ("overseer", "delay", "seconds"): 1.0})
    assert truck.overseer == dataclasses.replace(overseer_profile("truck"), delay=DelaySettings(seconds=1.0))
    assert build(ExperimentSettings).overseer == overseer_profile("car")
    on_bus = build(LearnerServiceSettings, given={("experiment", "backend"): "truck-sim"})
    assert on_bus.experiment.overseer == overseer_profile("truck") and on_bus.experiment.run == "default"
    dump(truck.resolved(), tmp_path / "config.toml")
    assert build(ExperimentSettings, config=tmp_path / "config.toml") == truck.resolved()


def test_a_sweep_names_any_setting_by_its_key_and_an_option_by_its_name():
    assert leaf_named(ExperimentSettings, "delay").key == "overseer.delay.seconds"
    assert leaf_named(ExperimentSettings, "overseer.delay.seconds").flag == "delay"
    assert leaf_named(ExperimentSettings, "train-steps").key == "learner.steps_per_iteration"
    assert leaf_named(ExperimentSettings, "overseer.danger.ttc_s").key == "overseer.danger.ttc_s"  # a file's setting, by its key
    with pytest.raises(SettingsError, match="no setting 'ttc_s'"):
        leaf_named(ExperimentSettings, "ttc_s")  # no option of that name
    with pytest.raises(SettingsError, match="no setting 'learner.seed'"):
        leaf_named(ExperimentSettings, "learner.seed")  # derived from seed


def test_the_real_truck_is_refused_by_lfi_experiment_before_anything_is_created(tmp_path):
    result = CliRunner().invoke(app, ["experiment", "--backend", "truck", "--runs-dir", str(tmp_path / "runs")])
    assert result.exit_code == 2 and "backend must be one of ('highway', 'truck-sim')" in result.output
    assert not (tmp_path / "runs").exists()
