import pytest

from estimator_svc.core.params import paper_parameters


def test_paper_values_and_derived_quantities() -> None:
    p = paper_parameters()
    assert p.mass_kg == 510.0
    assert p.wheel_radius_m == 0.3
    # FN = m g and J = Jw + Jr, exactly.
    assert p.normal_load_n == pytest.approx(510.0 * 9.81, rel=1e-15)
    assert p.wheel_inertia_kgm2 == pytest.approx(1.093, rel=1e-15)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("mass_kg", -1.0),
        ("wheel_radius_m", 0.0),
        ("lugre_stiffness_per_m", float("nan")),
        ("air_drag_kg_per_m", -0.1),
        ("stribeck_velocity_mps", float("inf")),
    ],
)
def test_invalid_values_are_rejected_with_the_field_name(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        paper_parameters().with_changes(**{field: value})


def test_static_friction_below_coulomb_is_rejected() -> None:
    with pytest.raises(ValueError, match="static_friction"):
        paper_parameters().with_changes(static_friction=0.3)
