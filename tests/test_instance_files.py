"""Instance files (`jaxvrp.env.instance_files`): Solomon and VRPLIB text onto the
environment, and every malformed or unrepresentable file stopped with the file and line
named."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxvrp import SERVED, VRPTW, example_file, read_instance, shipped_instances
from jaxvrp.env.instance_files import file_fleet

SOLOMON = """TINY

VEHICLE
NUMBER     CAPACITY
  2         50

CUSTOMER
CUST NO.  XCOORD.   YCOORD.    DEMAND   READY TIME  DUE DATE   SERVICE   TIME

    0       10       10        0           0        200         0
    1       13       14        5          20         40        10
    2       10       20        5           0        200         5
    3       30       10        5          50         90        10
"""

VRPLIB = """NAME : tiny
TYPE : VRPTW
DIMENSION : 4
EDGE_WEIGHT_TYPE : EUC_2D
CAPACITY : 50
NODE_COORD_SECTION
1 10 10
2 13 14
3 10 20
4 30 10
DEMAND_SECTION
1 0
2 5
3 5
4 5
TIME_WINDOW_SECTION
1 0 200
2 20 40
3 0 200
4 50 90
SERVICE_TIME_SECTION
1 0
2 10
3 5
4 10
DEPOT_SECTION
1
-1
EOF
"""


@pytest.mark.parametrize("text", [SOLOMON, VRPLIB], ids=["solomon", "vrplib"])
def test_read_instance_maps_a_file_onto_the_environment(tmp_path, text):
    path = tmp_path / "tiny.txt"
    path.write_text(text)
    cfg, inst = read_instance(path, num_vehicles=4)
    assert (cfg.num_customers, cfg.num_vehicles, cfg.horizon) == (3, 4, 200.0)
    assert cfg.speed_std == 0.0 and cfg.dynamic_ratio == 0.0
    np.testing.assert_array_equal(inst.depot_xy, [10, 10])
    np.testing.assert_array_equal(inst.customer_xy, [[13, 14], [10, 20], [30, 10]])
    np.testing.assert_array_equal(inst.ready, [20, 0, 50])
    np.testing.assert_array_equal(inst.due, [40, 200, 90])
    np.testing.assert_array_equal(inst.service, [10, 5, 10])
    assert inst.has_tw.tolist() == [True, False, True]
    np.testing.assert_array_equal(inst.speed, np.ones((4, 4)))  # exactly V
    np.testing.assert_array_equal(inst.reveal, 0)
    # The environment takes it as it is: customer 1 (5 km) is served on time at 20.
    env = VRPTW(cfg)
    state, _ = env.init(inst, 3, 3)
    state, ts = env.step(state, 1)
    assert float(ts.reward) == 1.0 and int(state.status[0]) == SERVED
    assert float(state.vehicle_avail[0]) == 30.0

    cfg2, noisy = read_instance(path, 4, speed_std=0.3, key=jax.random.key(0))
    assert cfg2.speed_std == 0.3
    speed = np.asarray(noisy.speed)
    assert speed.shape == (4, 4) and np.all(speed >= 0.1) and speed.std() > 0.05

    # Padded into larger buffers: the same first decision and outcome.
    big, padded = read_instance(path, num_vehicles=4, buffers=(7, 6))
    assert (big.num_customers, big.num_vehicles, big.horizon) == (7, 6, 200.0)
    assert (int(padded.num_customers), int(padded.num_vehicles)) == (3, 4)
    state, _ = VRPTW(big).init(padded, 5, 7)
    state, ts = VRPTW(big).step(state, 1)
    assert float(ts.reward) == 1.0 and float(state.vehicle_avail[0]) == 30.0
    with pytest.raises(ValueError, match="smaller than the instance"):
        read_instance(path, num_vehicles=4, buffers=(2, 6))


# (file name, text, the error it must raise): each a file the environment cannot take.
MALFORMED = [
    ("neither.txt", "hello\n", r"neither.txt: neither a Solomon file"),
    ("short.txt", SOLOMON.replace("10        5          50         90        10", ""),
     r"short.txt, line 13: a customer row .* needs 7 numbers; got 2"),
    ("nan.txt", SOLOMON.replace("13       14", "nan       14"),
     r"nan.txt, line 11: 'nan' is not a finite number"),
    ("inf.txt", VRPLIB.replace("4 50 90", "4 50 inf"),
     r"inf.txt, line 20: 'inf' is not a finite number"),
    ("huge.txt", SOLOMON.replace("13       14", "1e39       14"),
     r"huge.txt, line 11: '1e39' is beyond \+-1e\+09"),
    ("word.txt", SOLOMON.replace("13       14", "1x3       14"),
     r"word.txt, line 11: '1x3' is not a number"),
    ("service.txt", SOLOMON.replace("90        10", "90        -10"),
     r"service.txt, line 13: customer 3 has a negative service time"),
    ("ready.txt", SOLOMON.replace("20         40", "-20         40"),
     r"ready.txt, line 11: customer 1 has the window \[-20.0, 40.0\]"),
    ("negative.txt", VRPLIB.replace("3 10 20", "3 -10 20"),
     r"negative.txt, line 9: customer 2 has the coordinates \(-10, 20\); coordinates must be >= 0"),
    ("alone.txt", SOLOMON.split("    1       13")[0], r"alone.txt, line 10: no customers"),
    ("count.txt", VRPLIB.replace("DIMENSION : 4", "DIMENSION : 5"),
     r"count.txt: DIMENSION is 5 but NODE_COORD_SECTION has 4 rows \(lines 7-10\)"),
    ("twice.txt", SOLOMON.replace("    3 ", "    2 "),
     r"twice.txt, line 13: customer number 2 where 3 was expected"),
    ("horizon.txt", SOLOMON.replace("0           0        200", "0           0        -5"),
     r"horizon.txt, line 10: the depot's due time \(the horizon\) must be > 0"),
    ("window.txt", SOLOMON.replace("20         40", "40         20"),
     r"window.txt, line 11: customer 1 has the window \[40.0, 20.0\]"),
    ("depots.txt", VRPLIB.replace("DEPOT_SECTION\n1\n-1", "DEPOT_SECTION\n1\n2\n-1"),
     r"depots.txt: 2 depots"),
    ("past.txt", SOLOMON.replace("50         90", "250         290"),
     r"past.txt, line 13: customer 3 .* <= the horizon 200"),
    ("depot.txt", SOLOMON.replace("0           0        200", "0           5        200"),
     r"depot.txt, line 10: the depot's ready time is 5"),
    ("explicit.txt", VRPLIB.replace("EUC_2D", "EXPLICIT"),
     r"explicit.txt, line 4: EDGE_WEIGHT_TYPE EXPLICIT.*EUC_2D only"),
]  # fmt: skip


def test_malformed_files_stop_with_the_file_and_the_problem_named(tmp_path):
    def write(name, text):
        p = tmp_path / name
        p.write_text(text)
        return p

    with pytest.raises(ValueError, match="no such file"):
        read_instance(tmp_path / "missing.txt", 2)
    for name, text, error in MALFORMED:
        with pytest.raises(ValueError, match=error):
            read_instance(write(name, text), 2)
    good = write("good.txt", SOLOMON)
    with pytest.raises(ValueError, match=r"good.txt: EnvConfig\.num_vehicles"):
        read_instance(good, 0)
    with pytest.raises(ValueError, match="come from the file"):
        read_instance(good, 2, horizon=100.0)
    with pytest.raises(ValueError, match="needs a PRNG key"):
        read_instance(good, 2, speed_std=0.2)
    with pytest.raises(ValueError, match="speed_std"):
        read_instance(good, 2, speed_std=-1.0)


def test_a_file_of_ten_thousand_customers_reads_in_one_pass(tmp_path):
    rng = np.random.default_rng(0)
    xy = rng.integers(0, 1000, size=(10_000, 2))
    rows = "".join(f"{j + 1:6d} {x:5d} {y:5d} 1 0 5000 10\n" for j, (x, y) in enumerate(xy))
    path = tmp_path / "big.txt"
    path.write_text(SOLOMON.split("    1       13")[0].replace("200", "5000") + rows)
    cfg, inst = read_instance(path, num_vehicles=3)
    assert (cfg.num_customers, cfg.horizon) == (10_000, 5000.0)
    np.testing.assert_array_equal(inst.customer_xy, xy)
    assert inst.speed.shape == (3, 10_001)


@pytest.mark.parametrize("name,horizon", [("R101", 230.0), ("RC101", 240.0)])
def test_the_shipped_solomon_files_read_by_name_with_their_own_fleet(name, horizon):
    # R101 and RC101 ship with the package: read by name, their fleet (25) the file's
    path = example_file(name)
    assert path.is_file() and name in shipped_instances()
    assert file_fleet(name) == 25
    cfg, inst = read_instance(name)
    assert (cfg.num_customers, cfg.num_vehicles, cfg.horizon) == (100, 25, horizon)
    assert read_instance(f"{name}.txt", 7)[0].num_vehicles == 7  # the caller's fleet wins
    assert np.all(np.asarray(inst.due) >= np.asarray(inst.ready))
    state, ts = VRPTW(cfg).init(inst, 24, 100)
    assert bool(ts.observation.action_mask.any()) and not bool(state.done)
    with pytest.raises(ValueError, match=r"R102: no instance file of that name ships .*R101"):
        example_file("R102")


def test_the_fleet_is_the_file_s_when_none_is_given(tmp_path):
    solomon, vrplib = tmp_path / "s.txt", tmp_path / "v.txt"
    solomon.write_text(SOLOMON)
    assert file_fleet(solomon) == 2 and read_instance(solomon)[0].num_vehicles == 2
    vrplib.write_text(VRPLIB)  # no VEHICLES entry: the caller must say
    assert file_fleet(vrplib) is None
    with pytest.raises(ValueError, match=r"v\.txt: states no fleet size .*give num_vehicles"):
        read_instance(vrplib)
    vrplib.write_text(VRPLIB.replace("CAPACITY : 50", "CAPACITY : 50\nVEHICLES : 4"))
    assert file_fleet(vrplib) == 4 and read_instance(vrplib)[0].num_vehicles == 4
    solomon.write_text(SOLOMON.replace("  2         50", "  2.5       50"))
    with pytest.raises(ValueError, match=r"s\.txt, line 5: the fleet size '2.5' is not"):
        read_instance(solomon)
