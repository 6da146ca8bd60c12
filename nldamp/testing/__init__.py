"""The backend contract, shipped: the test mixins a backend's test suite runs (nldamp.testing.contract)."""
