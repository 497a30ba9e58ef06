/* Host unit tests of the firmware's portable core, with a mock platform.
 * Prints "N passed, N failed" and exits non-zero on any failure. */
#include <stdio.h>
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

static rig_core_t core;
static uint16_t seq;

static void feed(const mavlink_message_t *m, uint64_t now) {
  uint8_t b[MAVLINK_MAX_PACKET_LEN];
  uint16_t n = mavlink_msg_to_send_buffer(b, m);
  for (uint16_t i = 0; i < n; i++) core_on_byte(&core, b[i], now);
}
static void command(uint8_t cmd, uint16_t duty, uint64_t now) {
  mavlink_message_t m;
  mavlink_msg_rig_command_pack(255, 0, &m, duty, ++seq, cmd, 0);
  feed(&m, now);
}
static void param_set(uint8_t p, int32_t v, uint64_t now) {
  mavlink_message_t m; mavlink_msg_rig_param_set_pack(255, 0, &m, v, p); feed(&m, now);
}
static void fresh(void) { tx_len = 0; seq = 0; core_init(&core, 0); }

/* ---------------------------------------------------------------- tests */
static void test_powers_up_disarmed_and_reports(void) {
  fresh();
  core_poll(&core, 0);
  sent_t s = drain();
  CHECK(s.n_telem == 1 && s.n_hb == 1);
  CHECK(s.telem.state == RIG_STATE_DISARMED && s.telem.duty == 0 && out_duty == 0 && !out_en);
  CHECK((s.hb.custom_mode >> 24) == RIG_DIALECT);
  CHECK((s.hb.custom_mode & 0xFFFFFF) == ((RIG_FW_MAJOR << 16) | (RIG_FW_MINOR << 8) | RIG_FW_PATCH));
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
  core_poll(&core, MS(4));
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

static void test_watchdog_ramps_to_zero_then_disarms(void) {
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 65535, 0);
  core_poll(&core, MS(249));
  CHECK(out_duty == 65535 && !(core.faults & RIG_FAULT_FAILSAFE));
  core_poll(&core, MS(300));                       /* 50 ms into the ramp */
  CHECK((core.faults & RIG_FAULT_FAILSAFE) && out_duty > 20000 && out_duty < 45000);
  core_poll(&core, MS(360));
  CHECK(out_duty == 0 && core.state == RIG_STATE_DISARMED && !out_en);
  command(RIG_CMD_ARM, 0, MS(400));
  CHECK(core.state == RIG_STATE_ARMED && !(core.faults & RIG_FAULT_FAILSAFE));
}

static void test_keepalive_feeds_watchdog(void) {
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 10000, 0);
  for (int t = 100; t <= 2000; t += 100) { command(RIG_CMD_KEEPALIVE, 0, MS(t)); core_poll(&core, MS(t)); }
  CHECK(out_duty == 10000 && !(core.faults & RIG_FAULT_FAILSAFE));
}

static void test_estop_latches_until_cleared(void) {
  fresh();
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 40000, 0);
  command(RIG_CMD_ESTOP, 0, 0);
  CHECK(out_duty == 0 && core.state == RIG_STATE_ESTOP && (core.faults & RIG_FAULT_ESTOP));
  drain();
  command(RIG_CMD_ARM, 0, 0);
  sent_t s = drain();
  CHECK(s.ack.result == RIG_RESULT_DENIED_ESTOP && core.state == RIG_STATE_ESTOP);
  command(RIG_CMD_DISARM, 0, 0);
  CHECK(core.state == RIG_STATE_ESTOP);
  command(RIG_CMD_SET_DUTY, 40000, 0);
  CHECK(out_duty == 0);
  command(RIG_CMD_CLEAR_ESTOP, 0, 0);
  CHECK(core.state == RIG_STATE_DISARMED && !(core.faults & RIG_FAULT_ESTOP));
  command(RIG_CMD_ARM, 0, 0);
  command(RIG_CMD_SET_DUTY, 40000, 0);
  CHECK(out_duty == 40000);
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

static void test_overspeed_trips_while_armed_only(void) {
  fresh();
  core_on_edge(&core, 0); core_on_edge(&core, MS(5));   /* 5 ms < 10 ms limit, disarmed */
  core_poll(&core, MS(6));
  CHECK(!(core.faults & RIG_FAULT_OVERSPEED));
  command(RIG_CMD_ARM, 0, MS(6));
  command(RIG_CMD_SET_DUTY, 50000, MS(6));
  core_on_edge(&core, MS(20));                            /* 15 ms: fine */
  core_poll(&core, MS(20));
  CHECK(out_duty == 50000);
  core_on_edge(&core, MS(26));                            /* 6 ms: too fast */
  core_poll(&core, MS(26));
  CHECK((core.faults & RIG_FAULT_OVERSPEED) && out_duty == 0 && core.state == RIG_STATE_DISARMED);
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
  for (uint64_t t = 0; t < MS(1000); t += 200) core_poll(&core, t);   /* poll every 100 us */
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
  test_watchdog_ramps_to_zero_then_disarms();
  test_keepalive_feeds_watchdog();
  test_estop_latches_until_cleared();
  test_tach_periods_and_glitch_filter();
  test_tach_extend_across_timer_wrap();
  test_overspeed_trips_while_armed_only();
  test_garbage_and_bad_frames_are_counted_and_survived();
  test_params_validate_and_telemetry_rate_follows();
  printf("%d passed, %d failed\n", passed, failed);
  return failed != 0;
}
