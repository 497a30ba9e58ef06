/* Portable core of the rig firmware: commands, safety, parameters, tach, telemetry. */
#include "core.h"

#include <string.h>
#include "rigd/mavlink.h"

#ifdef __AVR__
#include <avr/io.h>
#include <avr/interrupt.h>
/* Shared with the capture ISR: read and write the multi-byte fields with interrupts off
 * (a 16/32/64-bit access is several byte accesses on AVR, and the ISR could run between). */
#define CRITICAL_BEGIN { uint8_t sreg_ = SREG; cli();
#define CRITICAL_END SREG = sreg_; }
#else
#define CRITICAL_BEGIN {
#define CRITICAL_END }
#endif

#define TICKS_PER_MS (1000ul * TICKS_PER_US)   /* unsigned long: int is 16 bits on AVR */
#define EDGE_SEEN 1u
#define EDGE_OVERSPEED 2u

static mavlink_message_t tx_msg;
static uint8_t tx_buf[MAVLINK_NUM_NON_PAYLOAD_BYTES + MAVLINK_MAX_PAYLOAD_LEN];
static mavlink_message_t rx_msg;
static mavlink_status_t rx_status;

uint64_t tach_extend(uint32_t overflows, uint16_t count, uint8_t overflow_pending) {
  /* An overflow that is pending (flag set, ISR not yet run) belongs to a count read after
   * it, i.e. a small count; a large count was read before the wrap. */
  uint64_t ovf = overflows;
  if (overflow_pending && count < 0x8000u) ovf++;
  return (ovf << 16) | count;
}

/* Replies are small; if even one does not fit the host's retry covers it. */
static void send(void) {
  uint16_t len = mavlink_msg_to_send_buffer(tx_buf, &tx_msg);
  (void)hal_uart_write(tx_buf, len);
}

/* The driver is enabled while ARMED, and in FAILSAFE while the ramp is above zero. */
static void apply_output(rig_core_t *c) {
  uint8_t enabled = c->state == RIG_STATE_ARMED || (c->state == RIG_STATE_FAILSAFE && c->duty != 0);
  hal_set_output(c->duty, c->direction, enabled);
}

/* Duty 0 at once (no ramp), in `new_state`. */
static void stop_motor(rig_core_t *c, uint8_t new_state) {
  c->duty = 0;
  c->duty_at_expiry = 0;
  c->driven = 0;                  /* the tach-loss bound starts again with the next duty */
  c->state = new_state;
  apply_output(c);
}

static void latch_estop(rig_core_t *c) {
  c->faults |= RIG_FAULT_ESTOP;
  stop_motor(c, RIG_STATE_ESTOP);
}

uint16_t failsafe_duty(uint16_t from, uint64_t elapsed) {
  /* duty = max(0, from - 65535 * elapsed_ms / FAILSAFE_RAMP_MS), elapsed_ms whole ms: the
   * 64-bit elapsed time is compared once, then only values below 100 ms are divided, so
   * the 32-bit product stays below 65535 * FAILSAFE_RAMP_MS however long it has been */
  if (elapsed >= (uint64_t)FAILSAFE_RAMP_MS * TICKS_PER_MS) return 0;
  uint32_t ms = (uint32_t)elapsed / TICKS_PER_MS;
  uint32_t drop = 65535ul * ms / FAILSAFE_RAMP_MS;
  return from > drop ? (uint16_t)(from - drop) : 0;
}

void core_init(rig_core_t *c, uint8_t reset_cause) {
  memset(c, 0, sizeof(*c));
  c->watchdog_ms = DEF_WATCHDOG_MS;
  c->telemetry_hz = DEF_TELEMETRY_HZ;
  c->min_edge_us = DEF_MIN_EDGE_US;
  c->max_duty = DEF_MAX_DUTY;
  c->pwm_hz = DEF_PWM_HZ;
  c->markers = DEF_MARKERS;
  c->overspeed_us = DEF_OVERSPEED_US;
  c->tach_loss_ms = DEF_TACH_LOSS_MS;
  c->breakaway_duty = DEF_BREAKAWAY_DUTY;
  c->state = RIG_STATE_DISARMED;   /* powers up disarmed */
  c->reset_cause = reset_cause & 0x0F;
  if (reset_cause & RIG_RESET_WATCHDOG) c->faults |= RIG_FAULT_WDT_RESET;
  memset(&rx_status, 0, sizeof(rx_status));
  hal_set_pwm_hz(c->pwm_hz);
  apply_output(c);
}

/* Capture ISR: records facts only (period, counts, an overspeed period seen); the main
 * loop decides what they mean for the state. */
void core_on_edge(rig_core_t *c, uint64_t ticks) {
  if (c->edge_flags & EDGE_SEEN) {
    uint64_t dt = ticks - c->last_edge_ticks;
    if (dt < (uint64_t)c->min_edge_us * TICKS_PER_US) {
      c->rejected_edges++;                    /* glitch: too close to the last edge */
      return;
    }
    c->previous_period_ticks = c->period_ticks;
    c->period_ticks = dt > 0xFFFFFFFFu ? 0xFFFFFFFFu : (uint32_t)dt;
    /* two periods in a row: one spurious edge (chatter) splits a period in two, and below
     * half the limit one of the halves is long */
    uint32_t limit = c->overspeed_us * TICKS_PER_US;
    if (c->overspeed_us && c->previous_period_ticks && c->period_ticks < limit && c->previous_period_ticks < limit)
      c->edge_flags |= EDGE_OVERSPEED;
  }
  c->edge_flags |= EDGE_SEEN;
  c->last_edge_ticks = ticks;
  c->edge_count++;
}

/* An overspeed period seen since the last check trips ARMED, or FAILSAFE while the ramp
 * still drives: FAILSAFE, OVERSPEED, duty 0 at once. Seen in another state, it is dropped. */
static void check_trips(rig_core_t *c) {
  uint8_t over;
  CRITICAL_BEGIN
  over = c->edge_flags & EDGE_OVERSPEED;
  c->edge_flags &= (uint8_t)~EDGE_OVERSPEED;
  CRITICAL_END
  if (over && (c->state == RIG_STATE_ARMED || (c->state == RIG_STATE_FAILSAFE && c->duty != 0))) {
    c->faults |= RIG_FAULT_OVERSPEED;
    stop_motor(c, RIG_STATE_FAILSAFE);
  }
}

/* ARMED with the duty above break-away and no tach edge for tach_loss_ms since the later of
 * the last edge and the duty rising above it: the tach is lost or the arm stalled, whatever
 * the host says. FAILSAFE, TACH_LOSS, duty 0 at once. */
static void check_tach_loss(rig_core_t *c, uint64_t now) {
  if (c->state != RIG_STATE_ARMED || !c->tach_loss_ms || c->duty <= c->breakaway_duty) {
    c->driven = 0;
    return;
  }
  if (!c->driven) { c->driven = 1; c->driven_since = now; }
  uint64_t quiet_from = c->driven_since, last_edge;
  uint8_t seen;
  CRITICAL_BEGIN
  last_edge = c->last_edge_ticks;
  seen = c->edge_flags & EDGE_SEEN;
  CRITICAL_END
  if (seen && last_edge > quiet_from) quiet_from = last_edge;
  if (now > quiet_from && now - quiet_from > (uint64_t)c->tach_loss_ms * TICKS_PER_MS) {
    c->faults |= RIG_FAULT_TACH_LOSS;
    stop_motor(c, RIG_STATE_FAILSAFE);
  }
}

/* The e-stop input, sampled every main-loop pass: the debounced level follows the raw one
 * once it has held for ESTOP_DEBOUNCE_US. Open latches ESTOP like the command. */
static void estop_input(rig_core_t *c, uint8_t raw_open, uint64_t now) {
  raw_open = raw_open ? 1 : 0;
  if (raw_open != c->estop_raw) { c->estop_raw = raw_open; c->estop_raw_since = now; }
  if (raw_open == c->estop_open ||
      now - c->estop_raw_since < (uint64_t)ESTOP_DEBOUNCE_US * TICKS_PER_US) return;
  c->estop_open = raw_open;
  if (raw_open) {
    c->faults |= RIG_FAULT_ESTOP_INPUT;
    latch_estop(c);
  } else {
    c->faults &= (uint8_t)~RIG_FAULT_ESTOP_INPUT;   /* ESTOP itself stays latched */
  }
}

/* The command watchdog and the FAILSAFE ramp; before every command and every poll, so a
 * command that comes after the expiry finds FAILSAFE however late the poll would be. */
static void check_watchdog(rig_core_t *c, uint64_t now) {
  uint32_t wd = (uint32_t)c->watchdog_ms * TICKS_PER_MS;
  if (c->state == RIG_STATE_ARMED && now > c->last_cmd_ticks && now - c->last_cmd_ticks > wd) {
    /* the PC went silent: FAILSAFE, the duty ramps down from the moment it expired */
    c->faults |= RIG_FAULT_FAILSAFE;
    c->state = RIG_STATE_FAILSAFE;
    c->duty_at_expiry = c->duty;
    c->t_expiry = c->last_cmd_ticks + wd;
    apply_output(c);                            /* at duty 0 already: disabled now */
  }
  if (c->state == RIG_STATE_FAILSAFE && c->duty != 0) {
    /* straight from the elapsed time: the same work whatever the gap since the last poll */
    uint16_t d = failsafe_duty(c->duty_at_expiry, now > c->t_expiry ? now - c->t_expiry : 0);
    if (d != c->duty) { c->duty = d; apply_output(c); }   /* at zero: output disabled */
  }
}

static uint8_t run_command(rig_core_t *c, const mavlink_rig_command_t *cmd) {
  switch (cmd->command) {
    case RIG_CMD_KEEPALIVE:
      return RIG_RESULT_OK;
    case RIG_CMD_SET_DUTY:
      if (c->state == RIG_STATE_ESTOP) return RIG_RESULT_DENIED_ESTOP;
      if (c->state == RIG_STATE_FAILSAFE) return RIG_RESULT_DENIED_FAILSAFE;
      if (c->state != RIG_STATE_ARMED) return RIG_RESULT_DENIED_DISARMED;
      if (cmd->direction > 1) return RIG_RESULT_BAD_ARGUMENT;
      if (cmd->direction != c->direction && c->duty != 0) return RIG_RESULT_DENIED_DIRECTION;
      c->direction = cmd->direction;
      c->duty = cmd->duty > c->max_duty ? c->max_duty : cmd->duty;
      apply_output(c);
      return RIG_RESULT_OK;
    case RIG_CMD_ARM:                           /* the only way out of FAILSAFE */
      if (c->state == RIG_STATE_ESTOP) return RIG_RESULT_DENIED_ESTOP;
      c->faults &= (uint8_t)~(RIG_FAULT_FAILSAFE | RIG_FAULT_OVERSPEED | RIG_FAULT_TACH_LOSS);
      stop_motor(c, RIG_STATE_ARMED);
      return RIG_RESULT_OK;
    case RIG_CMD_DISARM:                        /* FAILSAFE and ESTOP stay as they are */
      stop_motor(c, c->state == RIG_STATE_ARMED ? RIG_STATE_DISARMED : c->state);
      return RIG_RESULT_OK;
    case RIG_CMD_ESTOP:
      latch_estop(c);
      return RIG_RESULT_OK;
    case RIG_CMD_CLEAR_ESTOP:
      if (c->estop_open) return RIG_RESULT_DENIED_ESTOP;
      if (c->state == RIG_STATE_ESTOP) {
        c->faults &= (uint8_t)~RIG_FAULT_ESTOP;
        stop_motor(c, RIG_STATE_DISARMED);
      }
      return RIG_RESULT_OK;
    default:
      return RIG_RESULT_UNKNOWN;
  }
}

static int32_t param_value(const rig_core_t *c, uint8_t p) {
  switch (p) {
    case RIG_PARAM_WATCHDOG_MS: return c->watchdog_ms;
    case RIG_PARAM_TELEMETRY_HZ: return c->telemetry_hz;
    case RIG_PARAM_MIN_EDGE_US: return c->min_edge_us;
    case RIG_PARAM_MAX_DUTY: return c->max_duty;
    case RIG_PARAM_PWM_HZ: return c->pwm_hz;
    case RIG_PARAM_MARKERS_PER_REV: return c->markers;
    case RIG_PARAM_OVERSPEED_US: return c->overspeed_us;
    case RIG_PARAM_STACK_FREE: return hal_stack_free();
    case RIG_PARAM_TACH_LOSS_MS: return c->tach_loss_ms;
    case RIG_PARAM_BREAKAWAY_DUTY: return c->breakaway_duty;
    default: return -1;
  }
}

static uint8_t param_set(rig_core_t *c, uint8_t p, int32_t v) {
  switch (p) {
    case RIG_PARAM_WATCHDOG_MS:
      if (v < 20 || v > 5000) return RIG_RESULT_BAD_ARGUMENT;
      c->watchdog_ms = (uint16_t)v; return RIG_RESULT_OK;
    case RIG_PARAM_TELEMETRY_HZ:
      if (v < 1 || v > 200) return RIG_RESULT_BAD_ARGUMENT;
      c->telemetry_hz = (uint16_t)v; return RIG_RESULT_OK;
    case RIG_PARAM_MIN_EDGE_US:
      if (v < 0 || v > 60000) return RIG_RESULT_BAD_ARGUMENT;
      CRITICAL_BEGIN c->min_edge_us = (uint16_t)v; CRITICAL_END   /* the ISR reads it */
      return RIG_RESULT_OK;
    case RIG_PARAM_MAX_DUTY:
      if (v < 0 || v > 65535) return RIG_RESULT_BAD_ARGUMENT;
      c->max_duty = (uint16_t)v;
      if (c->duty_at_expiry > c->max_duty) c->duty_at_expiry = c->max_duty;
      if (c->duty > c->max_duty) { c->duty = c->max_duty; apply_output(c); }
      return RIG_RESULT_OK;
    case RIG_PARAM_PWM_HZ:
      if (!hal_set_pwm_hz(v)) return RIG_RESULT_BAD_ARGUMENT;
      c->pwm_hz = v; return RIG_RESULT_OK;
    case RIG_PARAM_MARKERS_PER_REV:
      if (v < 1 || v > 64) return RIG_RESULT_BAD_ARGUMENT;
      c->markers = (uint16_t)v; return RIG_RESULT_OK;
    case RIG_PARAM_OVERSPEED_US:
      if (v < 0 || v > OVERSPEED_US_MAX) return RIG_RESULT_BAD_ARGUMENT;
      CRITICAL_BEGIN c->overspeed_us = (uint32_t)v; CRITICAL_END  /* the ISR reads it */
      return RIG_RESULT_OK;
    case RIG_PARAM_STACK_FREE:
      return RIG_RESULT_BAD_ARGUMENT;           /* read-only */
    case RIG_PARAM_TACH_LOSS_MS:
      if (v < 0 || v > TACH_LOSS_MS_MAX) return RIG_RESULT_BAD_ARGUMENT;
      c->tach_loss_ms = (uint16_t)v; return RIG_RESULT_OK;
    case RIG_PARAM_BREAKAWAY_DUTY:
      if (v < 0 || v > 65535) return RIG_RESULT_BAD_ARGUMENT;
      c->breakaway_duty = (uint16_t)v; return RIG_RESULT_OK;
    default:
      return RIG_RESULT_UNKNOWN;
  }
}

static void handle(rig_core_t *c, const mavlink_message_t *m, uint64_t now) {
  switch (m->msgid) {
    case MAVLINK_MSG_ID_RIG_COMMAND: {
      mavlink_rig_command_t cmd;
      mavlink_msg_rig_command_decode(m, &cmd);
      check_trips(c);
      check_watchdog(c, now);
      c->last_cmd_ticks = now;                  /* any valid command feeds the watchdog */
      c->last_cmd_seq = cmd.seq;
      uint8_t result = run_command(c, &cmd);
      mavlink_msg_rig_ack_pack(RIG_SYSID, RIG_COMPID, &tx_msg, cmd.seq, cmd.command, result);
      send();
      break;
    }
    case MAVLINK_MSG_ID_RIG_PARAM_SET: {
      uint8_t p = mavlink_msg_rig_param_set_get_param(m);
      uint8_t result = param_set(c, p, mavlink_msg_rig_param_set_get_value(m));
      mavlink_msg_rig_param_value_pack(RIG_SYSID, RIG_COMPID, &tx_msg, param_value(c, p), p, result);
      send();
      break;
    }
    case MAVLINK_MSG_ID_RIG_PARAM_GET: {
      uint8_t p = mavlink_msg_rig_param_get_get_param(m);
      int32_t v = param_value(c, p);
      mavlink_msg_rig_param_value_pack(RIG_SYSID, RIG_COMPID, &tx_msg, v, p,
                                       v < 0 ? RIG_RESULT_UNKNOWN : RIG_RESULT_OK);
      send();
      break;
    }
    default:
      break;                                    /* e.g. the host's HEARTBEAT */
  }
}

void core_on_byte(rig_core_t *c, uint8_t byte, uint64_t now) {
  uint8_t r = mavlink_frame_char(MAVLINK_COMM_0, byte, &rx_msg, &rx_status);
  if (r == MAVLINK_FRAMING_OK) {
    handle(c, &rx_msg, now);
  } else if (r == MAVLINK_FRAMING_BAD_CRC || r == MAVLINK_FRAMING_BAD_SIGNATURE) {
    c->bad_frames++;                            /* bad CRC or unknown id: dropped */
  }
}

static void send_telemetry(rig_core_t *c, uint64_t now) {
  uint64_t last_edge;
  uint32_t count, period;
  uint16_t rejected;
  CRITICAL_BEGIN
  last_edge = c->last_edge_ticks;
  count = c->edge_count;
  period = c->period_ticks;
  rejected = c->rejected_edges;
  CRITICAL_END
  mavlink_msg_rig_telemetry_pack(RIG_SYSID, RIG_COMPID, &tx_msg, now / TICKS_PER_US, last_edge, count,
                                 period, c->duty, c->last_cmd_seq, rejected, c->bad_frames, c->state,
                                 c->faults, c->direction, c->reset_cause);
  uint16_t len = mavlink_msg_to_send_buffer(tx_buf, &tx_msg);
  if (hal_uart_write(tx_buf, len)) c->faults &= (uint8_t)~RIG_FAULT_TX_OVERFLOW;
  else c->faults |= RIG_FAULT_TX_OVERFLOW;
}

void core_poll(rig_core_t *c, uint64_t now, uint8_t estop_raw_open) {
  estop_input(c, estop_raw_open, now);
  check_trips(c);
  check_tach_loss(c, now);
  check_watchdog(c, now);
  uint32_t period = (1000000u / c->telemetry_hz) * TICKS_PER_US;
  if (now >= c->next_telemetry_ticks) {
    send_telemetry(c, now);
    c->next_telemetry_ticks += period;
    if (now >= c->next_telemetry_ticks) c->next_telemetry_ticks = now + period;  /* fell behind */
  }
  if (now >= c->next_heartbeat_ticks) {
    uint8_t status = c->state == RIG_STATE_ESTOP ? MAV_STATE_EMERGENCY
                   : c->state == RIG_STATE_FAILSAFE ? MAV_STATE_CRITICAL
                   : c->state == RIG_STATE_ARMED ? MAV_STATE_ACTIVE : MAV_STATE_STANDBY;
    uint32_t version = ((uint32_t)RIG_DIALECT << 24) | ((uint32_t)RIG_FW_MAJOR << 16) |
                       ((uint32_t)RIG_FW_MINOR << 8) | RIG_FW_PATCH;
    mavlink_msg_heartbeat_pack(RIG_SYSID, RIG_COMPID, &tx_msg, MAV_TYPE_GENERIC,
                               MAV_AUTOPILOT_INVALID, 0, version, status);
    send();
    c->next_heartbeat_ticks += 1000u * TICKS_PER_MS;
    if (now >= c->next_heartbeat_ticks) c->next_heartbeat_ticks = now + 1000u * TICKS_PER_MS;
  }
}
