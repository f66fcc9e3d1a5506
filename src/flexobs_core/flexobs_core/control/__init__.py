"""Control on the estimate: the example tracking controller and the offline closed loop."""
