"""examples/add_your_own_effect.py on small settings (its check is in tests/test_examples.py)."""

from tests.test_examples import EXAMPLES, SEPARATE, run_example


def test_the_plug_in_example(tmp_path):
    (path,) = [p for p in EXAMPLES if p.stem == SEPARATE[0]]
    run_example(path, tmp_path)
