"""Where she drives."""
