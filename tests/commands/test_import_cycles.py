"""Every package imports in one direction: no module of theirs is part of an import cycle, counting the imports
inside functions and those under ``TYPE_CHECKING`` (lint-imports checks the layers, not the cycles inside one layer)."""

import pytest

from sb3_guider.commands import parser as guider_parser
from sb3_guider.commands import reproduce as rep

grimp = pytest.importorskip("grimp")  # import-linter's graph builder (a dev dependency)

PACKAGES = tuple(
    f"sb3_guider.{name}"
    for name in ("commands", "zoo", "experiments", "evaluation", "guidance", "evolution", "ieqn", "iqn", "baselines", "common")
)


def _cycles(graph, package):
    for module in sorted(m for m in graph.modules if m == package or m.startswith(package + ".")):
        for imported in sorted(graph.find_modules_directly_imported_by(module)):
            back = graph.find_shortest_chain(importer=imported, imported=module)
            if back is not None:
                yield (module, *back)


@pytest.mark.parametrize("package", PACKAGES)
def test_no_module_of_the_package_is_in_an_import_cycle(package):
    graph = grimp.build_graph("sb3_guider", "guider_envs", cache_dir=None)
    assert list(_cycles(graph, package)) == []


def test_the_cycle_finder_sees_a_cycle_through_a_function_local_import(tmp_path, monkeypatch):
    package = tmp_path / "cyclic"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("from cyclic.b import g\n")
    (package / "b.py").write_text("def g():\n    from cyclic.a import g as f\n    return f\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    graph = grimp.build_graph("cyclic", cache_dir=None)
    assert list(_cycles(graph, "cyclic")) == [("cyclic.a", "cyclic.b", "cyclic.a"), ("cyclic.b", "cyclic.a", "cyclic.b")]


def test_the_parser_hands_reproduce_the_dispatcher_of_the_sub_commands(tmp_path):
    args = guider_parser.build_parser().parse_args(["reproduce", "--env", "maritime", "--out", str(tmp_path / "run")])
    assert args.dispatch is guider_parser.dispatch  # module-level: it reaches the spawned processes by name
    assert guider_parser.dispatch(["reproduce", "--env", "maritime", "--out", str(tmp_path / "run"), "--dry-run"]) == 0
    del args.dispatch
    with pytest.raises(ValueError, match=r"needs args\.dispatch"):
        rep.reproduce_main(args)
    assert not (tmp_path / "run").exists()  # refused before it wrote anything
