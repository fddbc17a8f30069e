"""Pure controllers: functions and small classes of (model, state, targets, dt)."""
