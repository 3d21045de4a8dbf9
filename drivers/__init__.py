"""Master-side CAN device drivers, one module per device profile."""
