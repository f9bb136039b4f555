"""rats.load_scenario: built-ins, files, dotted overrides, errors naming field and value."""

import pickle

import pytest

import rats


def test_builtins_load_and_name_themselves():
    names = rats.builtin_scenarios()
    assert "square_well" in names
    s = rats.load_scenario("square_well")
    assert s.name == "square_well"
    assert "embedded square_well" in s.source
    assert s.get("planner.nodes") == s.to_dict()["planner"]["nodes"]


def test_dotted_overrides_as_a_mapping_and_as_keywords():
    base = rats.load_scenario("square_well").get("planner.nodes")
    s = rats.load_scenario("square_well", {"planner.nodes": base + 1234})
    assert s.get("planner.nodes") == base + 1234
    assert s.overrides == {"planner.nodes": base + 1234}
    assert "planner.nodes = " in s.source
    k = rats.load_scenario("square_well", {"planner.nodes": 1}, planner__nodes=777, **{"plant.debris_loss_per_shot": 0.05})
    assert k.get("planner.nodes") == 777, "a keyword wins over the mapping"
    assert k.get("plant.debris_loss_per_shot") == pytest.approx(0.05)
    more = k.with_overrides({"run.max_shots": 9})
    assert (more.get("run.max_shots"), more.get("planner.nodes")) == (9, 777)


def test_a_file_loads_with_overrides(tiny):
    s = rats.load_scenario(tiny, {"grid.spacing_mm": 0.2})
    assert s.name == "tiny"
    assert str(tiny) in s.source
    assert s.get("grid.spacing_mm") == pytest.approx(0.2)


def test_an_unknown_field_raises_naming_the_field_and_value():
    with pytest.raises(rats.ScenarioError) as e:
        rats.load_scenario("square_well", {"planner.nodez": 4000})
    assert isinstance(e.value, ValueError)
    assert e.value.field == "planner.nodez"
    assert e.value.value == "4000"
    assert "nodez" in str(e.value) and "4000" in str(e.value)


def test_a_value_of_the_wrong_type_or_range_names_field_and_value():
    with pytest.raises(rats.ScenarioError) as e:
        rats.load_scenario("square_well", {"planner.nodes": "many"})
    assert e.value.field == "planner.nodes"
    assert "many" in e.value.value and "planner.nodes" in str(e.value)
    with pytest.raises(rats.ScenarioError) as e:
        rats.load_scenario("square_well", {"plant.debris_loss_per_shot": 1.5})
    assert "debris_loss_per_shot" in str(e.value) and "1.5" in str(e.value)


def test_an_unknown_scenario_lists_the_builtins():
    with pytest.raises(rats.ScenarioError) as e:
        rats.load_scenario("no_such_scenario")
    assert "no_such_scenario" in str(e.value) and "square_well" in str(e.value)


def test_a_value_python_cannot_express_in_toml_is_refused():
    with pytest.raises(rats.ScenarioError) as e:
        rats.load_scenario("square_well", {"planner.nodes": object()})
    assert e.value.field == "planner.nodes"


def test_a_scenario_pickles_with_its_overrides(tiny):
    s = rats.load_scenario(tiny, {"planner.nodes": 321})
    t = pickle.loads(pickle.dumps(s))
    assert (t.name, t.source, t.get("planner.nodes")) == (s.name, s.source, 321)
    assert t.to_dict() == s.to_dict()
