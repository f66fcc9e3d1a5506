"""flexobs_controller: example controller on the flexobs estimate (issue 9)."""
