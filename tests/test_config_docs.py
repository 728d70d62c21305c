"""Every RunConfig field is documented where it is defined; docs/configuration.md and
``pongexp config`` are rendered from those definitions."""

from __future__ import annotations

from dataclasses import fields

import pytest
from conftest import REPO
from typer.testing import CliRunner

from pongexp.cli import app
from pongexp.config import ConfigError, RunConfig, make_config
from pongexp.config_docs import field_docs, render_markdown, render_text

PAGE = REPO / "docs" / "configuration.md"


def test_configuration_page_is_current():
    assert PAGE.read_text(encoding="utf-8") == render_markdown(), (
        "docs/configuration.md is stale: pongexp config --markdown > docs/configuration.md"
    )


def test_every_field_has_a_meaning_and_its_values():
    docs = field_docs()
    assert [d.name for d in docs] == [f.name for f in fields(RunConfig)]
    for d in docs:
        assert d.doc and d.values, d.name
        assert "\n" not in d.doc, d.name


def test_the_command_lists_every_field_with_default_and_meaning():
    out = CliRunner().invoke(app, ["config"])
    assert out.exit_code == 0, out.output
    assert out.output == render_text()
    for d in field_docs():
        assert f"{d.name} = {d.default}  (" in out.output and d.doc in out.output
    md = CliRunner().invoke(app, ["config", "--markdown"])
    assert md.exit_code == 0 and md.output == render_markdown()


@pytest.mark.parametrize(
    "key, inside, outside",
    [("seed", 20_000, 20_001), ("num_envs", 256, 257), ("lr", 1.0, 0.0), ("eval_games", 1, 0)],
)
def test_the_documented_range_is_the_checked_one(key, inside, outside):
    shown = next(d.values for d in field_docs() if d.name == key)
    assert f"{inside:,}" in shown or repr(inside) in shown
    assert getattr(make_config({key: inside}), key) == inside
    with pytest.raises(ConfigError, match=key):
        make_config({key: outside})


def test_a_value_is_shown_as_a_study_file_writes_it():
    shown = {d.name: d.default for d in field_docs()}
    assert shown["algorithm"] == '"dqn"' and shown["stop_reward"] == "inf"
    assert shown["register_model"] == "true" and shown["lr"] == "0.0001"
