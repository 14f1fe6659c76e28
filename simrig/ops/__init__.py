"""The simulated rig as operators: the same keys and message types a real robot and scanner publish."""
