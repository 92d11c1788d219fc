import json

import pytest

from handvla.eval.scaling import nested_subset, plot_scaling


def test_subsets_are_nested_and_seeded():
    ids = [f"ep{i:03d}" for i in range(200)]
    small, mid, big = (nested_subset(ids, f, seed=3) for f in (0.01, 0.1, 0.5))
    assert (len(small), len(mid), len(big)) == (2, 20, 100)
    assert set(small) <= set(mid) <= set(big)
    assert nested_subset(list(reversed(ids)), 0.1, seed=3) == mid  # file order does not matter
    assert nested_subset(ids, 0.1, seed=4) != mid
    assert nested_subset(ids, 1.0, seed=0) == ids
    with pytest.raises(ValueError, match="fraction"):
        nested_subset(ids, 0.0, seed=0)


def test_plot_scaling(tmp_path):
    files = []
    for fraction, ade in ((0.01, 9.0), (0.1, 6.0), (1.0, 4.0)):
        path = tmp_path / f"r{fraction}.json"
        path.write_text(
            json.dumps({"settings": {"data_fraction": fraction}, "summary": {"all": {"ade_cm_best": ade}}})
        )
        files.append(path)
    out = plot_scaling(files, "summary.all.ade_cm_best", tmp_path / "scaling.png")
    assert out.stat().st_size > 1000
    (tmp_path / "bad.json").write_text(json.dumps({"summary": {}}))
    with pytest.raises(ValueError, match="data_fraction"):
        plot_scaling([tmp_path / "bad.json"], "summary.all.ade_cm_best", tmp_path / "x.png")
