"""Step-response identification of the actuator time constant tau from logged drives."""
