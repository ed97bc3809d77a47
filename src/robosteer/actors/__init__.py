from robosteer.actors.grounded import GroundedActor

__all__ = ["GroundedActor"]
