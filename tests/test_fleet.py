"""Fleet logic on hand-computed cases: the help queue, the allocation policies, the state clock and idle
accounting, the metrics, and the fleet loop's schedule (with scripted cells, no simulator)."""

import typing
from dataclasses import dataclass

import numpy as np
import pytest

from terdagger.fleet import (
    ALLOCATIONS,
    CurAllocation,
    EpisodeRecord,
    HelpQueue,
    HelpRequest,
    StateClock,
    fleet_metrics,
    make_allocation,
)
from terdagger.fleet.fleet import Fleet
from terdagger.fleet.run import episode_seeds
from terdagger.options import AllocationName, FleetOptions


def req(robot, score=1.0, threshold=0.0, constraint=False, uncertainty=0.0):
    return HelpRequest(robot=robot, t_s=0.0, score=score, threshold=threshold, constraint=constraint,
                       uncertainty=uncertainty)


def queue_of(*requests):
    q = HelpQueue()
    for r in requests:
        q.push(r)
    return q


def test_queue_order_and_uniqueness():
    q = queue_of(req(3), req(1), req(2))
    assert [r.robot for r in q.pending()] == [3, 1, 2] and [r.seq for r in q.pending()] == [0, 1, 2]
    with pytest.raises(ValueError, match="robot 1 is already"):
        q.push(req(1))
    assert q.pop(1).robot == 1 and 1 not in q and len(q) == 2
    q.push(req(1))
    assert [r.robot for r in q.pending()] == [3, 2, 1] and q.pending()[-1].seq == 3
    with pytest.raises(KeyError, match="robot 7 is not in the help queue"):
        q.pop(7)


def test_risk_is_the_score_over_the_threshold():
    assert req(0, score=13.5, threshold=11.0).risk == pytest.approx(2.5)
    assert req(0, score=9.0, threshold=11.0).risk == 0.0


def test_fifo_and_score():
    rng = np.random.default_rng(0)
    q = queue_of(req(4, score=2.0), req(0, score=9.0), req(2, score=9.0))
    assert make_allocation("fifo").choose(q.pending(), rng).robot == 4
    assert make_allocation("score").choose(q.pending(), rng).robot == 0  # 9.0 twice: the older one
    with pytest.raises(ValueError, match="no pending"):
        make_allocation("fifo").choose([], rng)


def test_cur_is_lexicographic_constraint_uncertainty_risk():
    rng = np.random.default_rng(0)
    cur = make_allocation("cur")
    high_risk = req(0, score=100.0, threshold=10.0)  # R = 90
    uncertain = req(1, score=11.0, threshold=10.0, uncertainty=0.002)  # U > 0, R = 1
    jammed = req(2, score=10.5, threshold=10.0, constraint=True)  # C = 1, R = 0.5
    assert cur.choose([high_risk, uncertain, jammed], rng).robot == 2
    assert cur.choose([high_risk, uncertain], rng).robot == 1
    assert cur.choose([req(3, score=12.0, threshold=10.0), high_risk], rng).robot == 0
    # thresholds below which U and R count as 0 (ifl_benchmark's risk_thresh / uncertainty_thresh)
    strict = CurAllocation(risk_thresh=100.0, uncertainty_thresh=0.01)
    assert strict.key(high_risk, 0.5) == (0.0, 0.0, 0.0, 0.5)
    assert strict.key(uncertain, 0.5) == (0.0, 0.0, 0.0, 0.5)
    # equal keys: the random tie-break picks each of them
    picks = {cur.choose([req(5), req(6)], np.random.default_rng(s)).robot for s in range(20)}
    assert picks == {5, 6}


def test_random_is_uniform():
    rng = np.random.default_rng(1)
    pending = [req(i) for i in range(3)]
    counts = np.bincount([make_allocation("random").choose(pending, rng).robot for _ in range(3000)], minlength=3)
    # 1000 expected each; binomial sd ~26: 6 sd either side
    assert np.all(np.abs(counts - 1000) < 160), counts


def test_allocation_names_match_the_cli_choices():
    assert typing.get_args(AllocationName) == tuple(ALLOCATIONS)
    with pytest.raises(ValueError, match="valid: fifo, score, cur, random"):
        make_allocation("priority")


def test_state_clock():
    c = StateClock(2)
    c.enter(0, "waiting", 2.0)
    c.enter(0, "assigned", 5.0)
    c.enter(0, "helped", 6.0)
    c.enter(0, "running", 11.0)
    tot = c.totals(12.0)
    assert tot[0] == {"running": 3.0, "waiting": 3.0, "assigned": 1.0, "helped": 5.0, "done": 0.0}
    assert tot[1]["running"] == 12.0
    with pytest.raises(ValueError, match="time went back"):
        c.enter(0, "done", 10.0)
    with pytest.raises(ValueError, match="unknown robot state"):
        c.enter(1, "sleeping", 13.0)


def test_metrics_hand_case():
    # robot 0: 100 s running, 20 s waiting, 5 s assigned, 15 s helped; robot 1: 180 s running, 60 s done
    secs = [
        {"running": 100.0, "waiting": 20.0, "assigned": 5.0, "helped": 15.0, "done": 100.0},
        {"running": 180.0, "waiting": 0.0, "assigned": 0.0, "helped": 0.0, "done": 60.0},
    ]
    eps = [
        EpisodeRecord(0, 1, True, "intervention", alarmed=True, false_alarm=True, human_s=20.0, correction_success=True,
                      stored=True),
        EpisodeRecord(0, 3, False, "jam"),
        EpisodeRecord(1, 2, True, "success"),
        EpisodeRecord(1, 4, True, "success"),
    ]
    m = fleet_metrics(eps, secs, human_busy_s=[20.0], fleet_s=240.0)
    assert m["robot_s"] == 320.0 and m["idle_s"] == 25.0
    assert m["idle_fraction"] == pytest.approx(25 / 320)
    assert m["human_s_per_robot_hour"] == pytest.approx(20 / (320 / 3600))  # 225 s per robot-hour
    assert m["successes"] == 3 and m["autonomous_successes"] == 2 and m["success_rate"] == 0.75
    assert m["successes_per_human_minute"] == pytest.approx(3 / (20 / 60))
    assert m["successes_per_hour"] == pytest.approx(3 / (240 / 3600))  # 45 insertions per hour
    assert m["false_alarms"] == 1 and m["false_alarms_per_episode"] == 0.25 and m["false_alarm_human_s"] == 20.0
    assert m["human_busy_fraction"] == pytest.approx(20 / 240)
    # ifl_benchmark's ROHE: successes - 0.01 * human actions, 20 s = 1000 steps of 20 ms
    assert m["rohe"] == pytest.approx(3 - 0.01 * 1000)
    none = fleet_metrics([], [dict.fromkeys(secs[0], 0.0)], [0.0], 0.0)
    assert none["idle_fraction"] is None and none["successes_per_human_minute"] is None


def test_episode_seeds_cover_each_seed_once():
    s = episode_seeds(200_000, 3, 4)
    assert s[0] == [200_000, 200_003, 200_006, 200_009] and s[2][0] == 200_002
    flat = [x for row in s for x in row]
    assert sorted(flat) == list(range(200_000, 200_012))


@pytest.mark.parametrize("field,value,match", [
    ("robots", 0, "robots must be an int >= 1"),
    ("reaction_delay_s", -1.0, "reaction_delay_s must be a finite number >= 0"),
    ("min_intervention_s", float("nan"), "min_intervention_s"),
    ("teleop_speed_m_s", 1.0, "teleop_speed_m_s"),
    ("token", "ab", "token must have at least 4"),
])
def test_fleet_options_refuse_bad_values(field, value, match):
    with pytest.raises(ValueError, match=match):
        FleetOptions(policy="x.pt", **{field: value})


# -- the fleet loop with scripted cells --------------------------------------------------------------------------
@dataclass
class _Alarm:
    step: int
    score: float
    false_alarm: bool = False


@dataclass
class _Correction:
    steps: int
    success: bool = True


class _Detector:
    threshold = 1.0


class ScriptedCell:
    """A cell whose policy alarms at a given tick of its episode (or ends it), and whose correction takes
    ``correction_steps`` steps; enough of ``fleet.cell.Cell`` for the fleet's loop."""

    def __init__(self, index, alarm_at=None, end_at=None, score=5.0, correction_steps=100):
        self.index, self.alarm_at, self.end_at, self.score = index, alarm_at, end_at, score
        self.correction_steps = correction_steps
        self.detector = _Detector()
        self.teleop = None
        self.interventions = 0

    def start(self, seed):
        self.seed, self.t, self.alarm, self.last_score = seed, 0, None, float("nan")

    def policy_step(self):
        return "step"

    def apply(self, step):
        self.last_score = self.score
        if self.alarm_at is not None and self.t == self.alarm_at:
            self.alarm = _Alarm(self.t, self.score)
            self.constraint = False
            return "alarm"
        self.t += 1
        if self.end_at is not None and self.t >= self.end_at:
            return "success"
        return None

    def intervene_sim(self, human):
        self.interventions += 1
        return _Correction(self.correction_steps)


def _fleet(cells, policy="fifo", reaction=1.0, minimum=5.0, episodes=1):
    for c in cells:  # the fleet reads these off the alarm
        c.alarm = None
    f = Fleet(cells, [[c.index * 10 + k for k in range(episodes)] for c in cells], make_allocation(policy),
              reaction_delay_s=reaction, min_intervention_s=minimum)
    return f


def _patch_alarm(cell):
    """Give the scripted alarm the fields the fleet's help request reads."""
    orig = cell.apply

    def apply(step):
        out = orig(step)
        if out == "alarm":
            a = cell.alarm
            cell.alarm = type("A", (), dict(step=a.step, score=a.score, threshold=1.0, constraint=False,
                                            uncertainty=0.0, false_alarm=a.false_alarm))()
        return out

    cell.apply = apply
    return cell


def test_idle_accounting_one_human_two_robots():
    """Robot 0 alarms in tick 10, robot 1 in tick 20; one simulated human, FIFO, 1 s reaction (50 ticks), at least
    5 s per intervention (250 ticks; the correction's 100 steps are shorter):
      robot 0: waiting [10, 11), assigned [11, 61), helped [61, 311), done at 311;
      robot 1: waiting [20, 311), assigned [311, 361), helped [361, 611), done at 611."""
    cells = [_patch_alarm(ScriptedCell(0, alarm_at=10)), _patch_alarm(ScriptedCell(1, alarm_at=20))]
    f = _fleet(cells)
    m = f.run()
    dt = 0.02
    assert f.end_tick == 611 and m["fleet_s"] == pytest.approx(611 * dt)
    tot = f.clock.totals(611 * dt)
    assert tot[0]["waiting"] == pytest.approx(1 * dt) and tot[0]["assigned"] == pytest.approx(50 * dt)
    assert tot[0]["helped"] == pytest.approx(250 * dt) and tot[0]["running"] == pytest.approx(10 * dt)
    assert tot[1]["waiting"] == pytest.approx(291 * dt) and tot[1]["helped"] == pytest.approx(250 * dt)
    assert m["idle_s"] == pytest.approx((51 + 341) * dt)
    assert m["idle_fraction"] == pytest.approx((51 + 341) / (311 + 611))
    assert m["human_s"] == pytest.approx(600 * dt) and m["interventions"] == 2 and m["successes"] == 2
    assert [e.idle_s for e in f.episodes] == pytest.approx([51 * dt, 341 * dt])
    assert [e.human_s for e in f.episodes] == pytest.approx([300 * dt, 300 * dt])


def test_a_long_correction_outlasts_the_minimum_and_zero_delay_starts_at_once():
    cells = [_patch_alarm(ScriptedCell(0, alarm_at=3, correction_steps=400))]
    f = _fleet(cells, reaction=0.0, minimum=5.0)
    m = f.run()
    # waiting [3, 4), helped [4, 404): the 400-step correction is longer than 250 ticks
    assert f.end_tick == 404 and m["idle_s"] == pytest.approx(0.02) and m["human_s"] == pytest.approx(8.0)


def test_score_policy_helps_the_higher_score_first_and_autonomous_episodes_cost_no_human():
    low = _patch_alarm(ScriptedCell(0, alarm_at=5, score=2.0))
    high = _patch_alarm(ScriptedCell(1, alarm_at=5, score=9.0))
    clean = ScriptedCell(2, end_at=30)
    f = _fleet([low, high, clean], policy="score", episodes=2)
    f.run()
    first = [e.robot for e in f.episodes if e.alarmed][0]
    assert first == 1
    auto = [e for e in f.episodes if e.robot == 2]
    assert len(auto) == 2 and all(e.success and e.human_s == 0 and not e.alarmed for e in auto)
    assert low.interventions == 2 and high.interventions == 2


def test_cli_user_errors_are_one_line(tmp_path, capsys):
    from terdagger.cli import main

    assert main(["fleet", "--policy", str(tmp_path / "missing.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "checkpoint" in err and "does not exist" in err
    assert main(["fleet", "--policy", "x.pt", "--robots", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "robots must be an int >= 1" in err
    assert main(["fleet", "--policy", "x.pt", "--allocation", "priority"]) == 2
    assert "priority" in capsys.readouterr().err


def test_actor_groups_split_robots_evenly():
    from terdagger.fleet.remote import actor_groups

    assert actor_groups(10, 4) == [[0, 1, 2, 3], [4, 5, 6], [7, 8, 9]]
    assert actor_groups(3, 4) == [[0, 1, 2]]
    assert actor_groups(2, 1) == [[0], [1]]
    for robots in range(1, 30):
        for per in range(1, 8):
            groups = actor_groups(robots, per)
            sizes = [len(g) for g in groups]
            assert sum(groups, []) == list(range(robots)) and max(sizes) <= per and max(sizes) - min(sizes) <= 1
            assert len(groups) == -(-robots // per)
    with pytest.raises(ValueError, match="must be >= 1"):
        actor_groups(0, 4)
