"""The paper's metrics: per-subtask counts, average length, final success rate."""

import pytest

from egoshot.evaluation.metrics import EpisodeResult, format_table, summarize

SUBTASKS = ("Reach", "Pull", "Leave", "Grab", "Place")


def result(i, length):
    return EpisodeResult(episode_ix=i, seed=i, variant="wheel", length=length, success=length == 5, steps=100,
                         sum_reward=float(length), max_reward=float(length), subtask_steps=list(range(length)))


def test_counts_length_and_success_as_the_paper_defines_them():
    s = summarize([result(i, n) for i, n in enumerate([5, 3, 0, 5])], SUBTASKS, eval_s=8.0)
    assert s["subtasks"] == {"Reach": 3, "Pull": 3, "Leave": 3, "Grab": 2, "Place": 2}
    assert s["average_length"] == pytest.approx(13 / 4)
    assert s["final_success_rate"] == 0.5
    assert s["aggregated"]["pc_success"] == 50.0 and s["aggregated"]["eval_ep_s"] == 2.0
    assert [e["episode_ix"] for e in s["per_episode"]] == [0, 1, 2, 3]
    assert format_table(s).splitlines()[1] == "3 | 3 | 3 | 2 | 2 | 3.250 | 0.500"


def test_no_episodes_is_an_error():
    with pytest.raises(ValueError):
        summarize([], SUBTASKS)


def test_a_trial_ends_where_its_policy_is_done():
    import numpy as np

    from egoshot.evaluation import rollout
    from egoshot.sim import make

    class Still:  # holds the arm still, and is done after 7 steps
        name = "still"

        def reset(self, env):
            self.steps, self.done = 0, False

        def act(self, obs):
            self.steps += 1
            self.done = self.steps >= 7
            return np.zeros(7)

    env = make("scale-grape", robot="panda")
    result = rollout(env, Still(), seed=3)
    env.close()
    assert result.steps == 7 and result.ended == "policy done" and not result.success
