"""Episode ends on the wire (TrajectoryChunk.episode_end_r_form): what the learner accepts,
and how it groups them for snapshot selection by the chunk's typed team size and table."""

import math

from services.update.learners import episode_ends_of_batch
from services.wire.limits import MAX_EPISODE_ENDS_PER_CHUNK, episode_ends_problem
from services.wire.proto import trajectory_pb2


def test_accepted_episode_ends_are_r_form_values_and_at_most_the_cap():
    assert episode_ends_problem([]) is None
    assert episode_ends_problem([0.0, 0.25, 1.0]) is None
    assert episode_ends_problem([1.0] * MAX_EPISODE_ENDS_PER_CHUNK) is None
    assert "at most" in episode_ends_problem([1.0] * (MAX_EPISODE_ENDS_PER_CHUNK + 1))
    for bad in (math.nan, math.inf, -0.5, 1.5, 1e9):
        assert "r_form lies in [0, 1]" in episode_ends_problem([0.5, bad]), bad


def test_typed_field_round_trips_and_groups_by_team_size_and_table():
    msg = trajectory_pb2.TrajectoryChunk(team_size=3, table="square")
    msg.episode_end_r_form.extend([0.5, 0.75])
    back = trajectory_pb2.TrajectoryChunk.FromString(msg.SerializeToString())
    assert list(back.episode_end_r_form) == [0.5, 0.75]
    chunks = [
        (back.team_size, back.table, back.episode_end_r_form),
        (2, "round", [0.1]),
        (3, "square", [0.25]),
        (2, "square", []),
    ]
    assert episode_ends_of_batch(chunks) == {(3, "square"): [0.5, 0.75, 0.25], (2, "round"): [0.1]}
