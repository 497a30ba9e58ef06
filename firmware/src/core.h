/* The portable core of the rig firmware: everything but the registers.
 * Compiled for the ATmega328P (main_avr.c) and for the host (test/test_core.c).
 * Time is in Timer1 ticks (0.5 us), extended to 64 bits past overflow. */
#ifndef RIG_CORE_H
#define RIG_CORE_H

#include <stdint.h>
#include "rig_config.h"

/* Supplied by the platform (main_avr.c, or the host test's mock). */
void hal_set_output(uint16_t duty, uint8_t direction, uint8_t enabled);
uint8_t hal_set_pwm_hz(int32_t hz);               /* 1 if supported */
uint8_t hal_uart_write(const uint8_t *buf, uint16_t len); /* 0 if it does not fit: dropped */
uint16_t hal_stack_free(void);

typedef struct {
  /* parameters */
  uint16_t watchdog_ms, telemetry_hz, min_edge_us, max_duty, markers, overspeed_us;
  int32_t pwm_hz;
  /* state */
  uint8_t state, faults, direction;
  uint16_t duty;                  /* applied now */
  uint16_t last_cmd_seq;
  uint64_t last_cmd_ticks;
  uint64_t last_ramp_ticks;
  /* tach */
  volatile uint64_t last_edge_ticks;
  volatile uint32_t edge_count, period_ticks;
  volatile uint16_t rejected_edges;
  volatile uint8_t edge_flags;    /* bit0: an edge was seen; bit1: overspeed seen in ISR */
  /* link */
  uint16_t bad_frames;
  uint8_t tx_seq;
  uint64_t next_telemetry_ticks, next_heartbeat_ticks;
} rig_core_t;

void core_init(rig_core_t *c, uint8_t reset_by_watchdog);
/* An input-capture edge at `ticks` (called from the capture ISR). */
void core_on_edge(rig_core_t *c, uint64_t ticks);
/* One received byte. */
void core_on_byte(rig_core_t *c, uint8_t byte, uint64_t now);
/* Housekeeping: failsafe, overspeed, telemetry and heartbeat; call often. */
void core_poll(rig_core_t *c, uint64_t now);

/* The 64-bit time of a 16-bit capture/count, given the overflow count read with it and
 * whether an overflow was pending but not yet counted when it was read. */
uint64_t tach_extend(uint32_t overflows, uint16_t count, uint8_t overflow_pending);

#endif
