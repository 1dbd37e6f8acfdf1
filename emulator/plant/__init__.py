"""The plant: thermal envelope, built-in house, hydronics, weather and disturbances, and the building they make."""
