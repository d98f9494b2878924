"""``guider risk-search prove``: what it takes from a finished search folder."""

import json

import pytest

import sb3_guider.experiments.risk_search as risk_search
from sb3_guider.cli import main

WINNER = "def risk_alpha(s):\n    return 0.3\n"


def _search(tmp_path, veto):
    finalists = [
        {"name": "evolved:g1-0", "source": WINNER},
        {"name": "best-constant", "source": "def risk_alpha(s):\n    return 0.61\n"},
    ]
    (tmp_path / "search.json").write_text(
        json.dumps({"veto": veto, "finalists": {"winner": "evolved:g1-0", "finalists": finalists}})
    )
    return str(tmp_path)


@pytest.mark.parametrize(
    ("veto", "flags", "played"),
    [
        ({"pgm": "safety/pgm.pt", "threshold": 0.4}, [], ("safety/pgm.pt", 0.4, 0.0)),  # the search's veto
        ({"pgm": "safety/pgm.pt", "threshold": 0.4, "penalty": 6.0}, [], ("safety/pgm.pt", 0.4, 6.0)),
        (
            {"pgm": "safety/pgm.pt", "threshold": 0.4, "penalty": 6.0},
            ["--veto", "other.pt", "--veto-threshold", "0.6", "--veto-penalty", "2"],
            ("other.pt", 0.6, 2.0),
        ),
        (None, [], (None, 0.5, 0.0)),  # a search without the veto proves without it
    ],
)
def test_prove_plays_under_the_searchs_veto_unless_told_otherwise(tmp_path, monkeypatch, capsys, veto, flags, played):
    calls = []

    def fake_prove(world, program, constant, checkpoints, trials, out, offset, with_art, name, veto, threshold, penalty):
        calls.append((program, constant, veto, threshold, penalty))
        return {"table": {}, "evolved_minus": {}}

    monkeypatch.setattr(risk_search, "prove", fake_prove)
    argv = ["risk-search", "prove", "--search", _search(tmp_path, veto), "--checkpoints", "a.zip", "b.zip", *flags]
    assert main(argv) == 0
    assert calls == [(WINNER, 0.61, *played)]
