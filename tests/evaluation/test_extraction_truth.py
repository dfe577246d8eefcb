"""The ground truth that extraction is scored against: events from the true gaps, the matched object."""

import numpy as np
import pytest

from egoshot.errors import UserError
from egoshot.evaluation.extraction import _match_object, true_events


def test_true_events_are_the_5mm_rule_on_the_true_gaps(tmp_path):
    """Close where both fingertips come within 5 mm, open where they leave past 7.5 mm (not where a resting
    finger shifts to 6 mm); a 2-frame brush is no grasp."""
    n = 100
    a, b = np.full(n, 0.1), np.full(n, 0.1)
    a[20:40] = -0.001  # pinched (the gap is signed: contact pushes in a little)
    a[30:34] = 0.006  # a finger resting on it shifts
    a[40:] = np.linspace(0.008, 0.05, n - 40)  # the fingers open and leave
    b[70:72] = 0.003  # brushes past the other object
    np.savez(tmp_path / "contact_gaps.npz", cup=a, plate=b)
    assert true_events(tmp_path) == [{"frame": 20, "event": "close", "object": "cup"},
                                     {"frame": 40, "event": "open", "object": "cup"}]
    with pytest.raises(UserError, match="synthesise it again"):
        true_events(tmp_path / "missing")
    (tmp_path / "contact_gaps.npz").write_text("not an npz")
    with pytest.raises(UserError, match="not a readable .npz"):
        true_events(tmp_path)


def test_a_tracked_cluster_is_the_true_object_it_moves_with():
    """A cabinet-and-drawer cluster that stays put is the cabinet, though the drawer's origin is nearer."""
    n = 50
    T_wc = np.tile(np.eye(4), (n, 1, 1))  # the camera is the world
    cabinet, drawer = np.tile(np.eye(4), (n, 1, 1)), np.tile(np.eye(4), (n, 1, 1))
    cabinet[:, :3, 3] = [0.0, 0.0, 0.1]
    drawer[:, 0, 3] = np.linspace(0.0, -0.2, n)  # pulled out 20 cm
    tracked = np.tile(np.eye(4), (n, 1, 1))
    tracked[:, :3, 3] = [0.01, 0.0, 0.0]  # the cluster's frame: nearer the drawer's origin, and static
    name, _ = _match_object(tracked, T_wc, {"cabinet": cabinet, "drawer": drawer}, 0, np.arange(n))
    assert name == "cabinet"
    moving = drawer.copy()  # a cluster that moves with the drawer is the drawer
    name, _ = _match_object(moving, T_wc, {"cabinet": cabinet, "drawer": drawer}, 0, np.arange(n))
    assert name == "drawer"
