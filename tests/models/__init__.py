"""Model descriptions built in code for the tests (not shipped in derive/models)."""
