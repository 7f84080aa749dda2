"""Client side of the appliance: subscribe to a studio, pose people, drive avatars, export."""
