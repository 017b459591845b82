"""Small hand-made grid scenarios for the tests."""

from cr_opt.scenario import Scenario, scenario_from_dict


def small_scenario(rows: list[str], cars: list[tuple], name: str = "test") -> Scenario:
    """``cars = [(start_front, start_back, goal_front, goal_back[, on_arrival])]`` on the map ``rows``."""
    vehicles = []
    for k, c in enumerate(cars):
        v = {"id": k, "start": {"front": list(c[0]), "back": list(c[1])},
             "goal": {"front": list(c[2]), "back": list(c[3])}}
        if len(c) > 4:
            v["on_arrival"] = c[4]
        vehicles.append(v)
    return scenario_from_dict({"name": name, "map": rows, "vehicles": vehicles})
