/* Host unit tests of the firmware's portable core, with a mock platform.
 * Prints "N passed, N failed" and exits non-zero on any failure. */
#include <stdio.h>
#include <time.h>
#include <string.h>

#include "core.h"
#include "rigd/mavlink.h"

static int passed, failed;
#define CHECK(cond) do { if (cond) passed++; else { failed++; \
  printf("FAIL %s:%d: %s\n", __FILE__, __LINE__, #cond); } } while (0)

/* ---------------------------------------------------------------- mock platform */
static uint16_t out_duty; static uint8_t out_dir, out_en;
static uint8_t tx[65536]; static size_t tx_len;
void hal_set_output(uint16_t d, uint8_t dir, uint8_t en) { out_duty = en ? d : 0; out_dir = dir; out_en = en; }
uint8_t hal_set_pwm_hz(int32_t hz) { return hz == 62500 || hz == 7812 || hz == 1953 || hz == 976 || hz == 488; }
uint8_t hal_uart_write(const uint8_t *b, uint16_t n) {
  if (tx_len + n > sizeof tx) return 0;
  memcpy(tx + tx_len, b, n); tx_len += n; return 1;
}
uint16_t hal_stack_free(void) { return 321; }

#define MS(x) ((uint64_t)(x) * 2000u)
#define US(x) ((uint64_t)(x) * 2u)
#define HOURS(x) (MS(x) * 3600000u)

static rig_core_t core;
static uint16_t seq;
static uint8_t estop_raw;           /* the e-stop input as the mock platform reads it */
static void poll(uint64_t now) { core_poll(&core, now, estop_raw); }

/* Decode everything the core sent; count by id and keep the last of each kind. */
typedef struct { int n_telem, n_hb, n_ack, n_param; mavlink_rig_telemetry_t telem; mavlink_rig_ack_t ack;
                 mavlink_rig_param_value_t param; mavlink_heartbeat_t hb; } sent_t;
static sent_t drain(void) {
  sent_t s; memset(&s, 0, sizeof s);
  mavlink_message_t buf, msg; mavlink_status_t st, rst;
  memset(&buf, 0, sizeof buf); memset(&st, 0, sizeof st);
  for (size_t i = 0; i < tx_len; i++) {
    if (mavlink_frame_char_buffer(&buf, &st, tx[i], &msg, &rst) != MAVLINK_FRAMING_OK) continue;
    switch (msg.msgid) {
      case MAVLINK_MSG_ID_RIG_TELEMETRY: s.n_telem++; mavlink_msg_rig_telemetry_decode(&msg, &s.telem); break;
      case MAVLINK_MSG_ID_HEARTBEAT: s.n_hb++; mavlink_msg_heartbeat_decode(&msg, &s.hb); break;
      case MAVLINK_MSG_ID_RIG_ACK: s.n_ack++; mavlink_msg_rig_ack_decode(&msg, &s.ack); break;
      case MAVLINK_MSG_ID_RIG_PARAM_VALUE: s.n_param++; mavlink_msg_rig_param_value_decode(&msg, &s.param); break;
    }
  }
  tx_len = 0;
  return s;
}

static void feed(const mavlink_message_t *m, uint64_t now) {
  uint8_t b[MAVLINK_MAX_PACKET_LEN];
  uint16_t n = mavlink_msg_to_send_buffer(b, m);
  for (uint16_t i = 0; i < n; i++) core_on_byte(&core, b[i], now);
}
static void command_dir(uint8_t cmd, uint16_t duty, uint8_t dir, uint64_t now) {
  mavlink_message_t m;
  mavlink_msg_rig_command_pack(255, 0, &m, duty, ++seq, cmd, dir);
  feed(&m, now);
}
static void command(uint8_t cmd, uint16_t duty, uint64_t now) { command_dir(cmd, duty, 0, now); }
/* the result of one command (and nothing else sent meanwhile is kept) */
static uint8_t result_of(uint8_t cmd, uint16_t duty, uint8_t dir, uint64_t now);
static void param_set(uint8_t p, int32_t v, uint64_t now) {
  mavlink_message_t m; mavlink_msg_rig_param_set_pack(255, 0, &m, v, p); feed(&m, now);
}
static void fresh(void) { tx_len = 0; seq = 0; estop_raw = 0; core_init(&core, RIG_RESET_POWER_ON); }
static uint8_t result_of(uint8_t cmd, uint16_t duty, uint8_t dir, uint64_t now) {
  drain();
  command_dir(cmd, duty, dir, now);
  sent_t s = drain();
  return s.n_ack == 1 && s.ack.seq == seq && s.ack.command == cmd ? s.ack.result : 0xFF;
}

/* ---------------------------------------------------------------- tests */
static void test_powers_up_disarmed_and_reports(void) {
  fresh();
  poll(0);
  sent_t s = drain();
  CHECK(s.n_telem == 1 && s.n_hb == 1);
  CHECK(s.telem.state == RIG_STATE_DISARMED && s.telem.duty == 0 && out_duty == 0 && !out_en);
  CHECK(s.telem.reset_cause == RIG_RESET_POWER_ON && !(s.telem.faults & RIG_FAULT_WDT_RESET));
  CHECK((s.hb.custom_mode >> 24) == RIG_DIALECT && RIG_DIALECT == RIG_DIALECT_VERSION_CURRENT);
  CHECK((s.hb.custom_mode & 0xFFFFFF) == 0x000200);         /* firmware 0.2.0 */
  CHECK(s.hb.system_status == MAV_STATE_STANDBY);
}

static void test_reset_cause_and_watchdog_reset_fault(void) {
  tx_len = 0; core_init(&core, RIG_RESET_WATCHDOG);
  poll(0);
  sent_t s = drain();
  CHECK(s.telem.reset_cause == RIG_RESET_WATCHDOG && (s.telem.faults & RIG_FAULT_WDT_RESET));
  CHECK(s.telem.state == RIG_STATE_DISARMED);
  tx_len = 0; core_init(&core, RIG_RESET_EXTERNAL | 0xF0);  /* only the four MCUSR flags */
  poll(0);
  s = drain();
  CHECK(s.telem.reset_cause == RIG_RESET_EXTERNAL && !(s.telem.faults & RIG_FAULT_WDT_RESET));
}

static void test_every_command_is_acked_and_feeds_the_watchdog(void) {
  fresh();
  CHECK(result_of(RIG_CMD_KEEPALIVE, 0, 0, 0) == RIG_RESULT_OK);
  CHECK(result_of(RIG_CMD_SET_DUTY, 100, 0, 0) == RIG_RESULT_DENIED_DISARMED);
  CHECK(result_of(99, 0, 0, 0) == RIG_RESULT_UNKNOWN);
  CHECK(result_of(RIG_CMD_ARM, 0, 0, 0) == RIG_RESULT_OK);
  CHECK(result_of(RIG_CMD_SET_DUTY, 100, 2, 0) == RIG_RESULT_BAD_ARGUMENT);
  /* refused and unknown commands feed it too */
  for (int t = 200; t <= 2000; t += 200) { (void)result_of(99, 0, 0, MS(t)); poll(MS(t)); }
  CHECK(core.state == RIG_STATE_ARMED && core.last_cmd_seq == seq);
  poll(MS(4));
  sent_t s = drain();
  (void)s;
}

static void test_duty_needs_arm_and_is_acknowledged(void) {
  fresh();
  command(RIG_CMD_SET_DUTY, 30000, MS(1));
  sent_t s = drain();
  CHECK(s.n_ack == 1 && s.ack.result == RIG_RESULT_DENIED_DISARMED && out_duty == 0);
  command(RIG_CMD_ARM, 0, MS(2));
  command(RIG_CMD_SET_DUTY, 30000, MS(3));
  s = drain();
  CHECK(s.n_ack == 2 && s.ack.result == RIG_RESULT_OK && s.ack.seq == seq);
  CHECK(out_duty == 30000 && out_en);
  poll(MS(4));
  s = drain();
  CHECK(s.telem.last_cmd_seq == seq && s.telem.duty == 30000 && s.telem.state == RIG_STATE_ARMED);
}

static void test_max_duty_clamps(void) {
  fresh();
  param_set(RIG_PARAM_MAX_DUTY, 20000, 0);
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 60000, 0);
  CHECK(out_duty == 20000);
}

static void test_watchdog_enters_failsafe_and_ramps_from_elapsed_time(void) {
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 65535, 0);
  poll(MS(250));
  CHECK(out_duty == 65535 && core.state == RIG_STATE_ARMED && !(core.faults & RIG_FAULT_FAILSAFE));
  poll(MS(250) + 1);                                 /* expired: ramp starts at 250 ms */
  CHECK(core.state == RIG_STATE_FAILSAFE && (core.faults & RIG_FAULT_FAILSAFE) && out_en);
  poll(MS(300));                                     /* 50 ms into the ramp */
  CHECK(out_duty == 65535 - 32767 && out_en);
  poll(MS(349));
  CHECK(out_duty == 65535 - 65535u * 99 / 100 && out_en);
  poll(MS(350));
  CHECK(out_duty == 0 && !out_en && core.state == RIG_STATE_FAILSAFE);
  poll(MS(5000));
  sent_t s = drain();
  CHECK(s.telem.state == RIG_STATE_FAILSAFE && s.telem.duty == 0 && (s.telem.faults & RIG_FAULT_FAILSAFE));
  CHECK(s.hb.system_status == MAV_STATE_CRITICAL);
  /* a ramp from a lower duty reaches zero sooner, from the same slope */
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 20000, 0);
  poll(MS(270));
  CHECK(out_duty == 20000 - 65535u * 20 / 100);
  poll(MS(281));
  CHECK(out_duty == 0 && !out_en && core.state == RIG_STATE_FAILSAFE);
  /* armed at duty 0: FAILSAFE at once, output off */
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  poll(MS(251));
  CHECK(core.state == RIG_STATE_FAILSAFE && !out_en);
}

static void test_failsafe_refuses_set_duty_until_arm(void) {
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 50000, 0);
  poll(MS(260));                                     /* 10 ms into the ramp */
  uint16_t d = out_duty;
  CHECK(core.state == RIG_STATE_FAILSAFE && d < 50000 && d > 0);
  CHECK(result_of(RIG_CMD_SET_DUTY, 60000, 0, MS(270)) == RIG_RESULT_DENIED_FAILSAFE);
  poll(MS(270));
  CHECK(out_duty < d && core.state == RIG_STATE_FAILSAFE);          /* still falling */
  CHECK(result_of(RIG_CMD_KEEPALIVE, 0, 0, MS(280)) == RIG_RESULT_OK);
  poll(MS(290));
  CHECK(out_duty == failsafe_duty(50000, MS(40)));                  /* commands do not move the ramp */
  poll(MS(400));
  CHECK(out_duty == 0 && !out_en);
  for (int t = 400; t < 1000; t += 30) {
    CHECK(result_of(RIG_CMD_SET_DUTY, 65535, 0, MS(t)) == RIG_RESULT_DENIED_FAILSAFE);
    poll(MS(t));
  }
  CHECK(out_duty == 0 && core.state == RIG_STATE_FAILSAFE);
  CHECK(result_of(RIG_CMD_DISARM, 0, 0, MS(1000)) == RIG_RESULT_OK && core.state == RIG_STATE_FAILSAFE);
  CHECK(result_of(RIG_CMD_CLEAR_ESTOP, 0, 0, MS(1000)) == RIG_RESULT_OK && core.state == RIG_STATE_FAILSAFE);
  CHECK(result_of(RIG_CMD_ARM, 0, 0, MS(1001)) == RIG_RESULT_OK);
  CHECK(core.state == RIG_STATE_ARMED && !(core.faults & RIG_FAULT_FAILSAFE) && out_duty == 0);
  CHECK(result_of(RIG_CMD_SET_DUTY, 30000, 0, MS(1002)) == RIG_RESULT_OK && out_duty == 30000 && out_en);
  /* DISARM during the ramp: duty 0 at once, FAILSAFE stays */
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 50000, 0);
  poll(MS(260));
  CHECK(out_duty > 0);
  CHECK(result_of(RIG_CMD_DISARM, 0, 0, MS(261)) == RIG_RESULT_OK);
  CHECK(out_duty == 0 && !out_en && core.state == RIG_STATE_FAILSAFE);
  poll(MS(262));
  CHECK(out_duty == 0 && !out_en);
  /* ESTOP during the ramp */
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 50000, 0);
  poll(MS(260));
  CHECK(result_of(RIG_CMD_ESTOP, 0, 0, MS(261)) == RIG_RESULT_OK && out_duty == 0 && core.state == RIG_STATE_ESTOP);
}

static void test_command_after_expiry_finds_failsafe_without_a_poll(void) {
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 40000, 0);
  CHECK(result_of(RIG_CMD_SET_DUTY, 40000, 0, MS(251)) == RIG_RESULT_DENIED_FAILSAFE);
  CHECK(core.state == RIG_STATE_FAILSAFE && out_duty == failsafe_duty(40000, MS(1)));
}

static void test_watchdog_expiry_after_hours_of_uptime(void) {
  fresh();
  param_set(RIG_PARAM_TACH_LOSS_MS, 0, 0);               /* no tach here: its trip is off */
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 65535, 0);
  uint64_t t = 0;
  for (; t < HOURS(3); t += MS(200)) { command(RIG_CMD_KEEPALIVE, 0, t); poll(t); }
  CHECK(core.state == RIG_STATE_ARMED && out_duty == 65535);
  uint64_t last = t - MS(200);
  poll(last + MS(250) + MS(50));
  CHECK(core.state == RIG_STATE_FAILSAFE && out_duty == 65535 - 32767);
  poll(last + MS(350));
  CHECK(out_duty == 0);
  /* re-armed an hour later, a second expiry ramps from its own start (no stale ramp) */
  t = last + HOURS(1);
  command(RIG_CMD_ARM, 0, t);
  command(RIG_CMD_SET_DUTY, 65535, t);
  for (uint64_t k = t; k < t + HOURS(1); k += MS(100)) { command(RIG_CMD_KEEPALIVE, 0, k); poll(k); }
  last = t + HOURS(1) - MS(100);
  poll(last + MS(250) + MS(10));
  CHECK(core.state == RIG_STATE_FAILSAFE && out_duty == 65535 - 6553);
  poll(last + MS(250) + MS(90));
  CHECK(out_duty == 65535 - 65535u * 90 / 100);
}

static void test_poll_after_a_very_long_gap_is_bounded(void) {
  CHECK(failsafe_duty(65535, 0) == 65535 && failsafe_duty(1, 0) == 1);
  CHECK(failsafe_duty(65535, MS(100)) == 0 && failsafe_duty(65535, ~0ull) == 0);
  CHECK(failsafe_duty(65535, (1ull << 32) + 5) == 0);   /* no 32-bit truncation of a long gap */
  int monotonic = 1;
  for (uint64_t e = 1; e < MS(101); e += 7) monotonic &= failsafe_duty(65535, e) <= failsafe_duty(65535, e - 1);
  CHECK(monotonic);
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 65535, 0);
  poll(MS(260));
  CHECK(out_duty > 0);
  clock_t c0 = clock();
  poll(1ull << 62);                                  /* ~73 000 years later */
  poll((1ull << 62) + 1);
  double dt = (double)(clock() - c0) / CLOCKS_PER_SEC;
  CHECK(out_duty == 0 && !out_en && core.state == RIG_STATE_FAILSAFE);
  CHECK(dt < 0.01);
  /* expiry first noticed after a very long gap: straight to zero */
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 65535, 0);
  c0 = clock();
  poll(HOURS(100000));
  dt = (double)(clock() - c0) / CLOCKS_PER_SEC;
  CHECK(core.state == RIG_STATE_FAILSAFE && out_duty == 0 && !out_en && dt < 0.01);
}

static void test_direction_changes_only_at_zero_duty(void) {
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  CHECK(result_of(RIG_CMD_SET_DUTY, 30000, 0, 0) == RIG_RESULT_OK);
  CHECK(result_of(RIG_CMD_SET_DUTY, 30000, 1, 0) == RIG_RESULT_DENIED_DIRECTION);
  CHECK(out_duty == 30000 && out_dir == 0 && core.direction == 0);
  CHECK(result_of(RIG_CMD_SET_DUTY, 0, 1, 0) == RIG_RESULT_DENIED_DIRECTION);   /* not even to 0 */
  CHECK(result_of(RIG_CMD_SET_DUTY, 10000, 0, 0) == RIG_RESULT_OK && out_duty == 10000);
  CHECK(result_of(RIG_CMD_SET_DUTY, 0, 0, 0) == RIG_RESULT_OK && out_duty == 0);
  CHECK(result_of(RIG_CMD_SET_DUTY, 20000, 1, 0) == RIG_RESULT_OK && out_dir == 1 && out_duty == 20000);
  CHECK(result_of(RIG_CMD_SET_DUTY, 20000, 0, 0) == RIG_RESULT_DENIED_DIRECTION && out_dir == 1);
}

static void test_keepalive_feeds_watchdog(void) {
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 10000, 0);
  for (int t = 100; t <= 2000; t += 100) { command(RIG_CMD_KEEPALIVE, 0, MS(t)); poll(MS(t)); }
  CHECK(out_duty == 10000 && !(core.faults & RIG_FAULT_FAILSAFE));
}

static void test_estop_latches_until_cleared(void) {
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 40000, 0);
  command(RIG_CMD_ESTOP, 0, 0);
  CHECK(out_duty == 0 && !out_en && core.state == RIG_STATE_ESTOP && (core.faults & RIG_FAULT_ESTOP));
  CHECK(result_of(RIG_CMD_ARM, 0, 0, 0) == RIG_RESULT_DENIED_ESTOP && core.state == RIG_STATE_ESTOP);
  CHECK(result_of(RIG_CMD_DISARM, 0, 0, 0) == RIG_RESULT_OK && core.state == RIG_STATE_ESTOP);
  CHECK(result_of(RIG_CMD_SET_DUTY, 40000, 0, 0) == RIG_RESULT_DENIED_ESTOP && out_duty == 0);
  poll(MS(1000));                                    /* no watchdog business in ESTOP */
  CHECK(core.state == RIG_STATE_ESTOP);
  CHECK(result_of(RIG_CMD_CLEAR_ESTOP, 0, 0, MS(1000)) == RIG_RESULT_OK);
  CHECK(core.state == RIG_STATE_DISARMED && !(core.faults & RIG_FAULT_ESTOP));
  CHECK(result_of(RIG_CMD_CLEAR_ESTOP, 0, 0, MS(1000)) == RIG_RESULT_OK && core.state == RIG_STATE_DISARMED);
  command(RIG_CMD_ARM, 0, MS(1000));
  command(RIG_CMD_SET_DUTY, 40000, MS(1000));
  CHECK(out_duty == 40000);
}

static void test_estop_input_debounced_latched_and_live(void) {
  fresh();
  command(RIG_CMD_ARM, 0, MS(1));
  command(RIG_CMD_SET_DUTY, 50000, MS(1));
  poll(MS(1));
  /* bounces shorter than the debounce do nothing */
  estop_raw = 1; poll(MS(2)); poll(MS(2) + US(150));
  estop_raw = 0; poll(MS(2) + US(160));
  estop_raw = 1; poll(MS(2) + US(170)); poll(MS(2) + US(360));
  CHECK(core.state == RIG_STATE_ARMED && out_duty == 50000 && !(core.faults & RIG_FAULT_ESTOP_INPUT));
  /* open for 200 us: latched like the ESTOP command */
  poll(MS(2) + US(370));
  CHECK(core.state == RIG_STATE_ESTOP && out_duty == 0 && !out_en);
  CHECK((core.faults & RIG_FAULT_ESTOP) && (core.faults & RIG_FAULT_ESTOP_INPUT));
  CHECK(result_of(RIG_CMD_CLEAR_ESTOP, 0, 0, MS(3)) == RIG_RESULT_DENIED_ESTOP && core.state == RIG_STATE_ESTOP);
  CHECK(result_of(RIG_CMD_ARM, 0, 0, MS(3)) == RIG_RESULT_DENIED_ESTOP);
  /* closed again: the input bit follows (debounced), ESTOP stays latched */
  estop_raw = 0; poll(MS(4)); poll(MS(4) + US(199));
  CHECK(core.faults & RIG_FAULT_ESTOP_INPUT);
  CHECK(result_of(RIG_CMD_CLEAR_ESTOP, 0, 0, MS(4) + US(199)) == RIG_RESULT_DENIED_ESTOP);
  poll(MS(4) + US(200));
  CHECK(!(core.faults & RIG_FAULT_ESTOP_INPUT) && core.state == RIG_STATE_ESTOP && (core.faults & RIG_FAULT_ESTOP));
  poll(MS(1000));
  sent_t s = drain();
  CHECK(s.telem.state == RIG_STATE_ESTOP && !(s.telem.faults & RIG_FAULT_ESTOP_INPUT) && s.hb.system_status == MAV_STATE_EMERGENCY);
  CHECK(result_of(RIG_CMD_CLEAR_ESTOP, 0, 0, MS(1000)) == RIG_RESULT_OK && core.state == RIG_STATE_DISARMED);
  CHECK(!(core.faults & RIG_FAULT_ESTOP));
  CHECK(result_of(RIG_CMD_ARM, 0, 0, MS(1000)) == RIG_RESULT_OK);
  CHECK(result_of(RIG_CMD_SET_DUTY, 1000, 0, MS(1000)) == RIG_RESULT_OK && out_duty == 1000);
  /* open from power-up (switch missing, wire broken): ESTOP after the debounce */
  fresh();
  estop_raw = 1;
  poll(0); poll(US(199));
  CHECK(core.state == RIG_STATE_DISARMED);
  poll(US(200));
  CHECK(core.state == RIG_STATE_ESTOP && (core.faults & RIG_FAULT_ESTOP_INPUT));
  /* open in FAILSAFE: ESTOP too */
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 50000, 0);
  poll(MS(260));
  estop_raw = 1; poll(MS(261)); poll(MS(261) + US(200));
  CHECK(core.state == RIG_STATE_ESTOP && out_duty == 0 && !out_en);
}

static void test_tach_periods_and_glitch_filter(void) {
  fresh();
  core_on_edge(&core, 1000);
  core_on_edge(&core, 1000 + 200000);             /* 100 ms */
  CHECK(core.edge_count == 2 && core.period_ticks == 200000 && core.last_edge_ticks == 201000);
  core_on_edge(&core, 201000 + 100);               /* 50 us later: a glitch */
  CHECK(core.edge_count == 2 && core.rejected_edges == 1 && core.last_edge_ticks == 201000);
  core_on_edge(&core, 201000 + 123457);
  CHECK(core.edge_count == 3 && core.period_ticks == 123457);
}

static void test_tach_extend_across_timer_wrap(void) {
  CHECK(tach_extend(5, 0x1234, 0) == ((5ull << 16) | 0x1234));
  CHECK(tach_extend(5, 0x0003, 1) == ((6ull << 16) | 0x0003));   /* wrapped, ISR not yet run */
  CHECK(tach_extend(5, 0xFFFE, 1) == ((5ull << 16) | 0xFFFE));   /* read before the wrap */
  CHECK(tach_extend(0xFFFFFFFFu, 0x0001, 1) == (0x100000000ull << 16 | 1));
  /* a period spanning several overflows comes out exact */
  fresh();
  core_on_edge(&core, tach_extend(7, 0xFFF0, 0));
  core_on_edge(&core, tach_extend(9, 0x0010, 1));
  CHECK(core.period_ticks == (uint32_t)(((10ull << 16) | 0x10) - ((7ull << 16) | 0xFFF0)));
}

static void test_overspeed_trips_to_failsafe_on_two_short_periods(void) {
  fresh();
  core_on_edge(&core, 0); core_on_edge(&core, MS(5));   /* 5 ms < 10 ms limit, disarmed */
  poll(MS(6));
  CHECK(!(core.faults & RIG_FAULT_OVERSPEED));
  command(RIG_CMD_ARM, 0, MS(6));
  command(RIG_CMD_SET_DUTY, 50000, MS(6));
  core_on_edge(&core, MS(20));                            /* 15 ms: fine */
  poll(MS(20));
  CHECK(out_duty == 50000 && core.state == RIG_STATE_ARMED);
  core_on_edge(&core, MS(26));                            /* 6 ms: one short (a spurious edge?) */
  poll(MS(26));
  CHECK(out_duty == 50000 && core.state == RIG_STATE_ARMED);
  core_on_edge(&core, MS(32));                            /* 6 ms again: too fast */
  poll(MS(32));
  CHECK((core.faults & RIG_FAULT_OVERSPEED) && out_duty == 0 && !out_en && core.state == RIG_STATE_FAILSAFE);
  CHECK(!(core.faults & RIG_FAULT_FAILSAFE));
  CHECK(result_of(RIG_CMD_SET_DUTY, 50000, 0, MS(33)) == RIG_RESULT_DENIED_FAILSAFE);
  CHECK(result_of(RIG_CMD_ARM, 0, 0, MS(34)) == RIG_RESULT_OK && !(core.faults & RIG_FAULT_OVERSPEED));
  /* an edge before a command is judged before the command: SET_DUTY finds FAILSAFE */
  command(RIG_CMD_SET_DUTY, 50000, MS(35));
  core_on_edge(&core, MS(37));
  CHECK(result_of(RIG_CMD_SET_DUTY, 60000, 0, MS(37)) == RIG_RESULT_DENIED_FAILSAFE && out_duty == 0);
  /* while the failsafe ramp still drives: duty 0 at once */
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 50000, 0);
  poll(MS(260));
  CHECK(out_duty > 0 && core.state == RIG_STATE_FAILSAFE);
  core_on_edge(&core, MS(261)); core_on_edge(&core, MS(262)); core_on_edge(&core, MS(263));
  poll(MS(263));
  CHECK(out_duty == 0 && !out_en && (core.faults & RIG_FAULT_OVERSPEED) && core.state == RIG_STATE_FAILSAFE);
  /* a long limit (one marker at a few rad/s): 32-bit, up to 2 s */
  fresh();
  param_set(RIG_PARAM_OVERSPEED_US, 2000001, 0);
  CHECK(core.overspeed_us == DEF_OVERSPEED_US);
  param_set(RIG_PARAM_OVERSPEED_US, 2000000, 0);
  command(RIG_CMD_ARM, 0, 0);
  core_on_edge(&core, MS(10)); core_on_edge(&core, MS(1510));     /* 1.5 s < 2 s ... */
  core_on_edge(&core, MS(3010));                                  /* ... twice */
  poll(MS(3010));
  CHECK(core.overspeed_us == 2000000 && (core.faults & RIG_FAULT_OVERSPEED) && core.state == RIG_STATE_FAILSAFE);
  /* overspeed off (0) */
  fresh();
  param_set(RIG_PARAM_OVERSPEED_US, 0, 0);
  command(RIG_CMD_ARM, 0, 0);
  core_on_edge(&core, MS(1)); core_on_edge(&core, MS(2));
  poll(MS(2));
  CHECK(core.state == RIG_STATE_ARMED && !(core.faults & RIG_FAULT_OVERSPEED));
}

static void test_tach_loss_trips_on_duty_without_edges(void) {
  fresh();
  CHECK(core.tach_loss_ms == DEF_TACH_LOSS_MS && core.breakaway_duty == DEF_BREAKAWAY_DUTY);
  param_set(RIG_PARAM_TACH_LOSS_MS, TACH_LOSS_MS_MAX + 1, 0);
  CHECK(core.tach_loss_ms == DEF_TACH_LOSS_MS);
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 30000, 0);                   /* above break-away, no edge */
  uint64_t t = 0;
  for (; t <= MS(2000); t += MS(100)) { command(RIG_CMD_KEEPALIVE, 0, t); poll(t); }
  CHECK(core.state == RIG_STATE_ARMED && out_duty == 30000);
  command(RIG_CMD_KEEPALIVE, 0, MS(2001)); poll(MS(2001));
  CHECK(core.state == RIG_STATE_FAILSAFE && (core.faults & RIG_FAULT_TACH_LOSS) && out_duty == 0 && !out_en);
  CHECK(result_of(RIG_CMD_ARM, 0, 0, MS(2002)) == RIG_RESULT_OK && !(core.faults & RIG_FAULT_TACH_LOSS));
  /* an edge restarts the bound; at or below break-away it never trips */
  command(RIG_CMD_SET_DUTY, 30000, MS(2003));
  for (t = MS(2003); t <= MS(3500); t += MS(100)) { command(RIG_CMD_KEEPALIVE, 0, t); poll(t); }
  core_on_edge(&core, MS(3500));
  for (; t <= MS(5400); t += MS(100)) { command(RIG_CMD_KEEPALIVE, 0, t); poll(t); }
  CHECK(core.state == RIG_STATE_ARMED);
  command(RIG_CMD_KEEPALIVE, 0, MS(5503)); poll(MS(5503));          /* 2003 ms after the edge */
  CHECK(core.state == RIG_STATE_FAILSAFE && (core.faults & RIG_FAULT_TACH_LOSS));
  command(RIG_CMD_ARM, 0, MS(5601));
  command(RIG_CMD_SET_DUTY, DEF_BREAKAWAY_DUTY, MS(5601));
  for (t = MS(5601); t <= MS(9000); t += MS(100)) { command(RIG_CMD_KEEPALIVE, 0, t); poll(t); }
  CHECK(core.state == RIG_STATE_ARMED);
  param_set(RIG_PARAM_TACH_LOSS_MS, 0, t);                /* off */
  command(RIG_CMD_SET_DUTY, 60000, t);
  for (uint64_t k = t; k <= t + MS(4000); k += MS(100)) { command(RIG_CMD_KEEPALIVE, 0, k); poll(k); }
  CHECK(core.state == RIG_STATE_ARMED);
}

static void test_garbage_and_bad_frames_are_counted_and_survived(void) {
  fresh();
  uint8_t junk[200];
  for (int i = 0; i < 200; i++) junk[i] = (uint8_t)(i * 37 + 11);
  for (int i = 0; i < 200; i++) core_on_byte(&core, junk[i], 0);
  /* a frame with a flipped payload byte: bad CRC */
  mavlink_message_t m; uint8_t b[MAVLINK_MAX_PACKET_LEN];
  mavlink_msg_rig_command_pack(255, 0, &m, 0, 99, RIG_CMD_ARM, 0);
  uint16_t n = mavlink_msg_to_send_buffer(b, &m);
  uint16_t before = core.bad_frames;
  b[11] ^= 0x40;
  for (uint16_t i = 0; i < n; i++) core_on_byte(&core, b[i], 0);
  CHECK(core.bad_frames == before + 1 && core.state == RIG_STATE_DISARMED);
  /* an unknown message id */
  mavlink_msg_rig_command_pack(255, 0, &m, 0, 98, RIG_CMD_ARM, 0);
  n = mavlink_msg_to_send_buffer(b, &m);
  b[7] = 0x77;                                            /* msgid low byte */
  for (uint16_t i = 0; i < n; i++) core_on_byte(&core, b[i], 0);
  CHECK(core.bad_frames == before + 2 && core.state == RIG_STATE_DISARMED);
  /* a truncated frame, then good ones: the parser resynchronises */
  mavlink_msg_rig_command_pack(255, 0, &m, 0, 97, RIG_CMD_ARM, 0);
  n = mavlink_msg_to_send_buffer(b, &m);
  for (uint16_t i = 0; i < n / 2; i++) core_on_byte(&core, b[i], 0);
  for (int k = 0; k < 3; k++) command(RIG_CMD_ARM, 0, 0);
  CHECK(core.state == RIG_STATE_ARMED);
  drain();
}

static void test_params_validate_and_telemetry_rate_follows(void) {
  fresh();
  param_set(RIG_PARAM_WATCHDOG_MS, 5, 0);
  sent_t s = drain();
  CHECK(s.n_param == 1 && s.param.result == RIG_RESULT_BAD_ARGUMENT && s.param.value == 250);
  param_set(RIG_PARAM_WATCHDOG_MS, 1000, 0);
  s = drain();
  CHECK(s.param.result == RIG_RESULT_OK && core.watchdog_ms == 1000);
  param_set(RIG_PARAM_PWM_HZ, 20000, 0);
  s = drain();
  CHECK(s.param.result == RIG_RESULT_BAD_ARGUMENT && core.pwm_hz == 62500);
  param_set(RIG_PARAM_TELEMETRY_HZ, 50, 0);
  drain();
  for (uint64_t t = 0; t < MS(1000); t += 200) poll(t);   /* poll every 100 us */
  s = drain();
  CHECK(s.n_telem == 50 || s.n_telem == 51);
  CHECK(s.n_hb == 1);
  mavlink_message_t m; mavlink_msg_rig_param_get_pack(255, 0, &m, RIG_PARAM_STACK_FREE); feed(&m, 0);
  s = drain();
  CHECK(s.param.value == 321 && s.param.result == RIG_RESULT_OK);
}

int main(void) {
  test_powers_up_disarmed_and_reports();
  test_duty_needs_arm_and_is_acknowledged();
  test_max_duty_clamps();
  test_reset_cause_and_watchdog_reset_fault();
  test_every_command_is_acked_and_feeds_the_watchdog();
  test_watchdog_enters_failsafe_and_ramps_from_elapsed_time();
  test_failsafe_refuses_set_duty_until_arm();
  test_command_after_expiry_finds_failsafe_without_a_poll();
  test_watchdog_expiry_after_hours_of_uptime();
  test_poll_after_a_very_long_gap_is_bounded();
  test_direction_changes_only_at_zero_duty();
  test_keepalive_feeds_watchdog();
  test_estop_latches_until_cleared();
  test_estop_input_debounced_latched_and_live();
  test_tach_periods_and_glitch_filter();
  test_tach_extend_across_timer_wrap();
  test_overspeed_trips_to_failsafe_on_two_short_periods();
  test_tach_loss_trips_on_duty_without_edges();
  test_garbage_and_bad_frames_are_counted_and_survived();
  test_params_validate_and_telemetry_rate_follows();
  printf("%d passed, %d failed\n", passed, failed);
  return failed != 0;
}
