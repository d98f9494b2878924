import numpy as np
import pytest
import torch as th

from sb3_guider.common.risk import RISK_DISTORTIONS, ConstantRisk, RiskAdapter, cpw, cvar, make_distortion, power, wang

U = th.linspace(0.0, 1.0, 101)


@pytest.mark.parametrize(
    "distortion", [cvar(1.0), cvar(0.3), wang(-0.75), wang(0.5), cpw(0.71), cpw(1.5), power(-2.0), power(1.0)]
)
def test_distortions_map_unit_interval_monotonically(distortion):
    taus = distortion(U)
    assert taus.shape == U.shape
    assert th.all(taus >= 0) and th.all(taus <= 1)
    assert th.all(taus[1:] >= taus[:-1] - 1e-6)


def test_identity_cases_and_known_values():
    assert th.allclose(cvar(1.0)(U), U)
    assert th.allclose(cvar(0.25)(U), 0.25 * U)
    assert th.allclose(wang(0.0)(U), U, atol=1e-5)
    assert th.allclose(cpw(1.0)(U), U, atol=1e-6)
    assert th.allclose(power(0.0)(U), U)
    # Risk-averse distortions move mass to low fractions, risk-seeking ones to high fractions
    assert wang(-0.75)(th.tensor([0.5])).item() < 0.5 < wang(0.75)(th.tensor([0.5])).item()
    assert power(-1.0)(th.tensor([0.25])).item() == pytest.approx(1 - 0.75**0.5)
    assert power(1.0)(th.tensor([0.25])).item() == pytest.approx(0.5)


def test_registry_and_bad_parameters():
    assert set(RISK_DISTORTIONS) == {"cvar", "wang", "cpw", "power"}
    assert th.allclose(make_distortion("cvar", 0.5)(U), 0.5 * U)
    with pytest.raises(ValueError, match="nope"):
        make_distortion("nope", 1.0)
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="alpha"):
            cvar(bad)
    with pytest.raises(ValueError, match="eta"):
        cpw(0.0)
    with pytest.raises(ValueError, match="eta"):
        wang(float("inf"))


def test_constant_risk_is_a_risk_adapter():
    adapter = ConstantRisk(0.4)
    assert isinstance(adapter, RiskAdapter)
    adapter.reset(np.ones(3, dtype=bool))
    np.testing.assert_allclose(adapter.alpha(np.zeros((3, 39))), [0.4, 0.4, 0.4])
    with pytest.raises(ValueError, match=r"1\.2"):
        ConstantRisk(1.2)
