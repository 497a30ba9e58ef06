<?xml version="1.0"?>
<!-- The rigd wire protocol: MAVLink 2, ids >= 42000 (v2 only), plus minimal.xml for
     HEARTBEAT. This file is the source of truth: C headers (firmware) and the Python
     module (rigd, sim) are generated from it by pymavlink's mavgen during the build.
     Bump RIG_DIALECT_VERSION on any change to a message below. -->
<mavlink>
  <include>minimal.xml</include>
  <version>3</version>
  <dialect>42</dialect>
  <enums>
    <enum name="RIG_DIALECT_VERSION">
      <description>Carried in HEARTBEAT.custom_mode bits 24-31; the host refuses others.</description>
      <entry value="2" name="RIG_DIALECT_VERSION_CURRENT"/>
    </enum>
    <enum name="RIG_CMD">
      <entry value="0" name="RIG_CMD_KEEPALIVE"><description>Feeds the command watchdog only.</description></entry>
      <entry value="1" name="RIG_CMD_SET_DUTY"><description>duty (0..65535 of full scale) and direction; needs ARMED.</description></entry>
      <entry value="2" name="RIG_CMD_ARM"><description>Allow the motor to be driven (duty 0); the only way out of FAILSAFE; clears FAILSAFE and OVERSPEED. Refused in ESTOP.</description></entry>
      <entry value="3" name="RIG_CMD_DISARM"><description>Duty to zero at once; disarmed (FAILSAFE and ESTOP stay as they are).</description></entry>
      <entry value="4" name="RIG_CMD_ESTOP"><description>Latched stop; only CLEAR_ESTOP releases it.</description></entry>
      <entry value="5" name="RIG_CMD_CLEAR_ESTOP"><description>Release the e-stop latch (to disarmed); refused while the e-stop input is open.</description></entry>
    </enum>
    <enum name="RIG_RESULT">
      <entry value="0" name="RIG_RESULT_OK"/>
      <entry value="1" name="RIG_RESULT_DENIED_ESTOP"><description>Refused: e-stop latched.</description></entry>
      <entry value="2" name="RIG_RESULT_DENIED_DISARMED"><description>Refused: not armed.</description></entry>
      <entry value="3" name="RIG_RESULT_BAD_ARGUMENT"/>
      <entry value="4" name="RIG_RESULT_UNKNOWN"/>
      <entry value="5" name="RIG_RESULT_DENIED_FAILSAFE"><description>Refused: the command watchdog expired (FAILSAFE); only ARM leaves it.</description></entry>
      <entry value="6" name="RIG_RESULT_DENIED_DIRECTION"><description>Refused: a direction change needs zero duty first.</description></entry>
    </enum>
    <enum name="RIG_STATE">
      <entry value="0" name="RIG_STATE_DISARMED"/>
      <entry value="1" name="RIG_STATE_ARMED"/>
      <entry value="2" name="RIG_STATE_ESTOP"><description>Latched stop (command or input); only CLEAR_ESTOP leaves it.</description></entry>
      <entry value="3" name="RIG_STATE_FAILSAFE"><description>Command watchdog expired: duty ramping to zero, then held at zero, output disabled; only ARM leaves it.</description></entry>
    </enum>
    <enum name="RIG_FAULT" bitmask="true">
      <entry value="1" name="RIG_FAULT_FAILSAFE"><description>Command watchdog expired: duty ramped to zero.</description></entry>
      <entry value="2" name="RIG_FAULT_ESTOP"><description>E-stop latched.</description></entry>
      <entry value="4" name="RIG_FAULT_OVERSPEED"><description>The two latest edge periods both fell below the overspeed limit while armed (one spurious edge cannot trip it below half the limit).</description></entry>
      <entry value="8" name="RIG_FAULT_WDT_RESET"><description>The last reset was by the hardware watchdog.</description></entry>
      <entry value="16" name="RIG_FAULT_TX_OVERFLOW"><description>A telemetry frame was dropped for lack of UART buffer.</description></entry>
      <entry value="32" name="RIG_FAULT_ESTOP_INPUT"><description>The e-stop input is open now (switch pressed or wire broken), debounced.</description></entry>
      <entry value="64" name="RIG_FAULT_TACH_LOSS"><description>The MCU's own tach-loss trip: duty above BREAKAWAY_DUTY with no tach edge for TACH_LOSS_MS while armed.</description></entry>
    </enum>
    <enum name="RIG_PARAM">
      <entry value="0" name="RIG_PARAM_WATCHDOG_MS"><description>Command watchdog timeout, ms (default 250; 20..5000).</description></entry>
      <entry value="1" name="RIG_PARAM_TELEMETRY_HZ"><description>Telemetry rate, Hz (default 100; 1..200).</description></entry>
      <entry value="2" name="RIG_PARAM_MIN_EDGE_US"><description>Glitch filter: edges closer than this are rejected and counted, us (default 200).</description></entry>
      <entry value="3" name="RIG_PARAM_MAX_DUTY"><description>Duty clamp, 0..65535 (default 65535).</description></entry>
      <entry value="4" name="RIG_PARAM_PWM_HZ"><description>PWM frequency, Hz: 62500, 7812, 1953, 976 or 488 (default 62500).</description></entry>
      <entry value="5" name="RIG_PARAM_MARKERS_PER_REV"><description>Tach markers per revolution, informational for the host (default 1).</description></entry>
      <entry value="6" name="RIG_PARAM_OVERSPEED_US"><description>Overspeed trip: the two latest edge periods both below this while armed, us (default 10000; 0 = off; up to 2000000). rigd pushes 1.1 x its max speed at every arm.</description></entry>
      <entry value="7" name="RIG_PARAM_STACK_FREE"><description>Read-only: bytes of stack never touched since reset (high-water mark).</description></entry>
      <entry value="8" name="RIG_PARAM_TACH_LOSS_MS"><description>Tach-loss trip: duty above BREAKAWAY_DUTY and no tach edge for this long while armed: FAILSAFE, TACH_LOSS, duty 0 at once, ms (default 2000; 0 = off; up to 10000).</description></entry>
      <entry value="9" name="RIG_PARAM_BREAKAWAY_DUTY"><description>The duty (0..65535) above which the arm must turn, for the tach-loss trip (default 13107, 0.2). rigd pushes its model's duty for two marker pitches within TACH_LOSS_MS at every arm.</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="42000" name="RIG_TELEMETRY">
      <description>Raw facts from the MCU; the host estimates speed from them.</description>
      <field type="uint64_t" name="time_us" units="us">MCU clock (Timer1, 0.5 us ticks / 2).</field>
      <field type="uint64_t" name="last_edge_ticks">Timestamp of the last accepted tach edge, 0.5 us ticks.</field>
      <field type="uint32_t" name="edge_count">Accepted tach edges since power-up.</field>
      <field type="uint32_t" name="edge_period_ticks">Period between the last two accepted edges, 0.5 us ticks (0: none yet).</field>
      <field type="uint16_t" name="duty">Duty now applied, 0..65535 of full scale.</field>
      <field type="uint16_t" name="last_cmd_seq">Sequence number of the last command accepted.</field>
      <field type="uint16_t" name="rejected_edges">Edges rejected by the glitch filter.</field>
      <field type="uint16_t" name="bad_frames">Frames dropped: bad CRC, unknown id, or malformed.</field>
      <field type="uint8_t" name="state" enum="RIG_STATE">Arm state.</field>
      <field type="uint8_t" name="faults" enum="RIG_FAULT" display="bitmask">Fault bits.</field>
      <field type="uint8_t" name="direction">0 forward, 1 reverse.</field>
      <field type="uint8_t" name="reset_cause">MCUSR at boot: 1 power-on, 2 external (reset pin / USB DTR), 4 brown-out, 8 watchdog.</field>
    </message>
    <message id="42001" name="RIG_COMMAND">
      <description>A command from the host; every one feeds the command watchdog.</description>
      <field type="uint16_t" name="duty">Duty for SET_DUTY, 0..65535.</field>
      <field type="uint16_t" name="seq">Host sequence number, echoed in RIG_ACK.</field>
      <field type="uint8_t" name="command" enum="RIG_CMD">What to do.</field>
      <field type="uint8_t" name="direction">For SET_DUTY: 0 forward, 1 reverse.</field>
    </message>
    <message id="42002" name="RIG_ACK">
      <description>Reply to every RIG_COMMAND.</description>
      <field type="uint16_t" name="seq">The command's sequence number.</field>
      <field type="uint8_t" name="command" enum="RIG_CMD">The command acknowledged.</field>
      <field type="uint8_t" name="result" enum="RIG_RESULT">Outcome.</field>
    </message>
    <message id="42003" name="RIG_PARAM_SET">
      <description>Set a parameter; answered by RIG_PARAM_VALUE.</description>
      <field type="int32_t" name="value">New value.</field>
      <field type="uint8_t" name="param" enum="RIG_PARAM">Which.</field>
    </message>
    <message id="42004" name="RIG_PARAM_GET">
      <description>Read a parameter; answered by RIG_PARAM_VALUE.</description>
      <field type="uint8_t" name="param" enum="RIG_PARAM">Which.</field>
    </message>
    <message id="42005" name="RIG_PARAM_VALUE">
      <description>Reply to RIG_PARAM_SET and RIG_PARAM_GET: the value now in force.</description>
      <field type="int32_t" name="value">Value in force.</field>
      <field type="uint8_t" name="param" enum="RIG_PARAM">Which.</field>
      <field type="uint8_t" name="result" enum="RIG_RESULT">OK, or why a set was refused.</field>
    </message>
  </messages>
</mavlink>
