"""Deployment helpers for LeRobot's own deployment commands: `policy_server` (LeRobot's async-inference
server with this plugin registered) and `lekiwi` (the robot action processor step for LeKiwi's base)."""
