-- sprayswarm pump guard for ArduCopter (Lua scripting; SCR_ENABLE = 1, reboot once).
--
-- The agent drives the pump on a plain servo output with MAV_CMD_DO_SET_SERVO, and ArduPilot
-- holds that PWM until told otherwise. If the companion computer dies, the GCS failsafe
-- (FS_GCS_ENABLE) flies RTL, but the pump would keep its last PWM all the way home. This script
-- sets the pump output to its "off" PWM whenever the vehicle is not in GUIDED (the mode the agent
-- flies in) or not armed, so a failsafe RTL, LAND or an operator's mode change stops the spray,
-- and a stale spray command that arrives in another mode is undone within one period.
--
-- Parameters (a table of its own, prefix SPRY_):
--   SPRY_ENABLE   1 = guard on
--   SPRY_OUT      the pump's servo output, 1-based (spray.servo_output; SERVOn_FUNCTION = 0)
--   SPRY_OFF_PWM  the pump's "off" PWM, µs (spray.pwm_min_us)

local TABLE_KEY = 87
local PERIOD_MS = 100
local MODE_GUIDED = 4

assert(param:add_table(TABLE_KEY, "SPRY_", 3), "sprayswarm pump guard: cannot add the SPRY_ parameters")
param:add_param(TABLE_KEY, 1, "ENABLE", 1)
param:add_param(TABLE_KEY, 2, "OUT", 9)
param:add_param(TABLE_KEY, 3, "OFF_PWM", 1000)

local was_guarding = false

local function update()
  if param:get("SPRY_ENABLE") ~= 1 then
    return update, 1000
  end
  local guard = (vehicle:get_mode() ~= MODE_GUIDED) or (not arming:is_armed())
  if guard then
    local chan = math.floor(param:get("SPRY_OUT")) - 1
    local off = math.floor(param:get("SPRY_OFF_PWM"))
    SRV_Channels:set_output_pwm_chan(chan, off)
    if not was_guarding and arming:is_armed() then
      gcs:send_text(4, string.format("sprayswarm: pump off (SERVO%d %d us) outside GUIDED", chan + 1, off))
    end
  end
  was_guarding = guard
  return update, PERIOD_MS
end

gcs:send_text(6, "sprayswarm: pump guard running")
return update, 1000
