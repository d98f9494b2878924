import subprocess
import sys
import textwrap


def test_engine_imports_and_steps_with_numpy_only():
    """The simulator core must not need SB3, torch, gymnasium, PettingZoo or matplotlib."""
    code = textwrap.dedent(
        """
        import sys
        BLOCKED = ("torch", "stable_baselines3", "sb3_contrib", "gymnasium", "pettingzoo", "matplotlib", "sb3_guider")

        class Blocker:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(f"blocked: {name}")
                return None

        sys.meta_path.insert(0, Blocker())
        import numpy as np
        import guider_envs
        from guider_envs import BatchedWorld, ScenarioConfig, paper_curriculum
        from guider_envs.scripted import steer_to_goal
        world = BatchedWorld(2, ScenarioConfig(n_robots=3), seed=0)
        obs = world.reset()
        world.step(steer_to_goal(obs))
        assert paper_curriculum().scenario_at(0).n_robots == 3
        print("ok", sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED))
        """
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok []"
