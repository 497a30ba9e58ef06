/* The portable core of the rig firmware: everything but the registers.
 * Compiled for the ATmega328P (main_avr.c) and for the host (test/test_core.c).
 * Time is in Timer1 ticks (0.5 us), extended to 64 bits past overflow.
 *
 * Concurrency: core_on_edge runs in the capture ISR; everything else in the main loop.
 * The ISR writes the tach fields and reads min_edge_us and overspeed_us: the main loop
 * reads the former and writes the latter with interrupts off (CRITICAL_* in core.c), so
 * no multi-byte value is ever seen half-written. The ISR only records facts; every state
 * change happens in the main loop. */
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
  /* parameters (min_edge_us and overspeed_us are read by the capture ISR) */
  uint16_t watchdog_ms, telemetry_hz, max_duty, markers;
  uint16_t tach_loss_ms, breakaway_duty;   /* the tach-loss trip (0 ms = off) */
  volatile uint16_t min_edge_us;
  volatile uint32_t overspeed_us;   /* up to 2 s: one marker at a few rad/s */
  int32_t pwm_hz;
  /* state (main loop only) */
  uint8_t state, faults, direction, reset_cause;
  uint16_t duty;                  /* applied now */
  uint16_t duty_at_expiry;        /* FAILSAFE: the ramp starts here ... */
  uint64_t t_expiry;              /* ... at this time (last command + watchdog) */
  uint16_t last_cmd_seq;
  uint64_t last_cmd_ticks;
  /* e-stop input: debounced level (1 = open = stop) and the raw level's last change */
  uint8_t estop_open, estop_raw;
  uint64_t estop_raw_since;
  /* tach loss: duty above breakaway_duty since driven_since (driven = 1) */
  uint8_t driven;
  uint64_t driven_since;
  /* tach (written by the capture ISR) */
  volatile uint64_t last_edge_ticks;
  volatile uint32_t edge_count, period_ticks;
  volatile uint32_t previous_period_ticks;    /* the one before (0: none yet) */
  volatile uint16_t rejected_edges;
  volatile uint8_t edge_flags;    /* bit0: an edge was seen; bit1: an overspeed period seen */
  /* link */
  uint16_t bad_frames;
  uint64_t next_telemetry_ticks, next_heartbeat_ticks;
} rig_core_t;

/* reset_cause: MCUSR at boot (1 power-on, 2 external, 4 brown-out, 8 watchdog). */
void core_init(rig_core_t *c, uint8_t reset_cause);
/* An input-capture edge at `ticks` (called from the capture ISR). */
void core_on_edge(rig_core_t *c, uint64_t ticks);
/* One received byte. */
void core_on_byte(rig_core_t *c, uint8_t byte, uint64_t now);
/* Housekeeping, every main-loop pass: e-stop input (raw level, 1 = open), overspeed, tach
 * loss, command watchdog and failsafe ramp, telemetry and heartbeat. Bounded work per call
 * however long since the last one. */
void core_poll(rig_core_t *c, uint64_t now, uint8_t estop_raw_open);

/* The FAILSAFE ramp: duty `elapsed` ticks after expiry from `from` (no loop, 32-bit). */
uint16_t failsafe_duty(uint16_t from, uint64_t elapsed);

/* The 64-bit time of a 16-bit capture/count, given the overflow count read with it and
 * whether an overflow was pending but not yet counted when it was read. */
uint64_t tach_extend(uint32_t overflows, uint16_t count, uint8_t overflow_pending);

#endif
