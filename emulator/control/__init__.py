"""The controllers of the closed loop: rule-based, oracle MPC, and the plain HTTP client of the served DPC law."""
