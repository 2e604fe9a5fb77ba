from tests.fixtures.v2x_registry import service  # noqa: F401  (the fixture every test here reads)
