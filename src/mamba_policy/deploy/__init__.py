"""Putting a policy on a robot: fast samplers, and (to come) the policy server and client."""
