import dataclasses

import pytest

from pongexp.config import (
    MAX_SEED,
    ConfigError,
    RunConfig,
    load_study,
    make_config,
    parse_override,
    seed_of_tag,
)


def test_defaults_are_the_papers_settings():
    c = RunConfig()
    assert (c.lr, c.loss, c.gamma, c.batch_size, c.replay_size) == (1e-4, "mse", 0.99, 128, 10_000)
    assert (c.eps_start, c.eps_end, c.eps_decay_steps) == (1.0, 0.02, 200_000)
    assert (c.episodes, c.train_every, c.target_update) == (400, 1, 0)
    assert (c.frame_skip, c.repeat_action_probability, c.max_episode_frames) == (4, 0.25, 108_000)


@pytest.mark.parametrize(
    "values, needle",
    [
        ({"algorithm": "ppo"}, "algorithm"),
        ({"lr": -1.0}, "lr"),
        ({"lr": 0.0}, "lr"),
        ({"batch_size": "32"}, "batch_size"),
        ({"batch_size": 2.5}, "batch_size"),
        ({"eps_end": 1.5}, "eps_end"),
        ({"no_such_knob": 1}, "no_such_knob"),
        ({"register_model": 1}, "register_model"),
        ({"register": "best"}, "register"),  # nothing to choose from without evaluations
        ({"register": "last"}, "register"),
        (
            {"memory": "lstm", "n_step": 10, "replay_size": 80, "num_envs": 8, "batch_size": 8},
            "seq_len",
        ),
    ],
)
def test_bad_values_name_the_key(values, needle):
    with pytest.raises(ConfigError) as e:
        make_config(values)
    msg = str(e.value)
    assert needle in msg and "\n" not in msg


def test_int_is_accepted_for_float_fields():
    assert make_config({"lr": 1}).lr == 1.0


def test_override_parsing():
    assert parse_override("lr=3e-4") == ("lr", 3e-4)
    assert parse_override("algorithm=sarsa") == ("algorithm", "sarsa")
    assert parse_override('precision = "bf16"') == ("precision", "bf16")
    with pytest.raises(ConfigError):
        parse_override("bogus=1")


def test_paper_study_has_the_grid(tmp_path):
    from conftest import REPO

    study = load_study(REPO / "studies" / "paper.toml")
    cells = study.cells()
    assert study.name == "paper" and len(cells) == 4 * 5
    assert {(c.algorithm, c.memory) for c in cells} == {
        (a, m) for a in ("dqn", "sarsa") for m in ("none", "lstm")
    }
    assert len({c.cell_key for c in cells}) == 20
    one = study.run_config({"algorithm": "sarsa", "memory": "lstm", "seed": 3})
    assert (one.algorithm, one.memory, one.seed, one.study) == ("sarsa", "lstm", 3, "paper")


def test_study_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[study]\nname="x"\n[grid]\nseed = []\n')
    with pytest.raises(ConfigError, match="empty axis"):
        load_study(bad)
    bad.write_text("[run]\nlearning_rate = 1e-3\n")
    with pytest.raises(ConfigError, match="learning_rate"):
        load_study(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_study(tmp_path / "missing.toml")


def test_config_hash_ignores_bookkeeping_only():
    a = RunConfig()
    assert dataclasses.replace(a, log_every=7).config_hash == a.config_hash
    assert dataclasses.replace(a, eval_every=5000, eval_games=4).config_hash == a.config_hash
    assert dataclasses.replace(a, lr=3e-4).config_hash != a.config_hash


def test_replace_checks_like_make_config_and_keeps_the_class():
    @dataclasses.dataclass(frozen=True)
    class Kept(RunConfig):
        pass

    cfg = Kept(**dataclasses.asdict(make_config({"seed": 3})))
    copy = cfg.replace(lr=1)
    assert type(copy) is Kept and copy.lr == 1.0 and copy.seed == 3
    for bad in ({"lr": -1.0}, {"no_such_knob": 1}, {"eps_end": 0.5, "eps_start": 0.1}):
        with pytest.raises(ConfigError):
            cfg.replace(**bad)


def test_a_runs_logged_params_read_back_as_its_config():
    from pongexp.config import config_from_params

    cfg = make_config({"algorithm": "sarsa", "memory": "lstm", "seed": 7, "frame_skip": 3})
    keys = ("algorithm", "memory", "seed", "frame_skip", "repeat_action_probability", "lr")
    back = config_from_params({**cfg.to_params(), "gone": "x"}, keys)
    assert back.algorithm == "sarsa" and back.memory == "lstm" and back.seed == 7
    assert back.frame_skip == 3 and back.repeat_action_probability == 0.25
    assert back.episodes == RunConfig().episodes  # not asked for: the default
    with pytest.raises(ConfigError, match="frame_skip: logged value 'three' is not a int"):
        config_from_params({"frame_skip": "three"}, keys)
    with pytest.raises(ConfigError, match="memory: 'gru' is not one of"):
        config_from_params({"memory": "gru"}, keys)


@pytest.mark.parametrize(
    "text, needle",
    [
        ("[grid]\nseed = [0, 0]\n", r"grid.seed: 0 is repeated"),
        ("[grid]\nlr = [1e-4, 0.0001]\n", r"grid.lr: 0.0001 is repeated"),
        ('[study]\nnmae = "typo"\n', r"study: unknown key 'nmae'"),
        ("[run]\nseed = 5\n[grid]\nseed = [0, 1]\n", r"grid.seed: also set in \[run\]"),
        ('[run]\nstudy = "other"\n', r"run.study: a run's study is the file's"),
        (
            "[grid]\nseed = "
            + str(list(range(101)))
            + "\nlr = "
            + str([i * 1e-5 + 1e-5 for i in range(100)])
            + "\n",
            r"grid: 10,100 cells; a study has at most 10,000",
        ),
    ],
)
def test_a_study_file_that_would_be_misread_is_refused(text, needle, tmp_path):
    # each of these once ran something other than what the file says (a cell twice that
    # never counted as done, a name from the file's name, a [run] value silently replaced)
    p = tmp_path / "s.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=needle):
        load_study(p)


def test_set_study_is_refused():
    with pytest.raises(ConfigError, match="--set study: a run's study is its file's"):
        parse_override("study=other")


def test_a_seed_tag_is_read_only_as_str_wrote_a_seed():
    assert [seed_of_tag(t) for t in ("0", "7", str(MAX_SEED))] == [0, 7, MAX_SEED]
    for bad in (str(MAX_SEED + 1), "abc", "-1", "1.5", " 1", "", "١", "9" * 10, 5, None):
        assert seed_of_tag(bad) is None, bad
