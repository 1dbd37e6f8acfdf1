"""The load test: many virtual buildings against one service, and its report."""
