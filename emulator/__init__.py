"""White-box emulator of a multi-zone hydronically heated house, its weather, and the closed-loop clients."""
