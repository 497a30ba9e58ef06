/* ATmega328P platform: timers, capture, UART, PWM with dithering, watchdogs.
 *
 * Pins (Arduino Uno/Nano):  D11 / PB3 / OC2A  PWM to the motor driver
 *                           D7  / PD7         direction
 *                           D6  / PD6         driver enable (high while armed)
 *                           D8  / PB0 / ICP1  tach pulse in (rising edge)
 *                           D13 / PB5         LED: on while armed
 *                           D4  / PD4         e-stop input: normally-closed switch to GND,
 *                                             internal pull-up; high (open) = stop
 * Timer1 (F_CPU/8, 0.5 us) is the clock and the tach capture; Timer2 makes the PWM.
 * PD2/PD3 are left unused (simavr polls external interrupts on them when low).
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <stdint.h>

#include "core.h"

#define RX_SIZE 64u    /* powers of two: the index arithmetic wraps with a mask */
#define TX_SIZE 128u

static rig_core_t core;
static volatile uint32_t t1_overflows;
static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail;
static volatile uint8_t pwm_hi, pwm_frac_hi;
static volatile uint16_t pwm_frac, pwm_acc;
/* Optiboot clears MCUSR and passes the reset flags in r2: saved here before anything
 * touches r2 (.init0 runs first; .noinit is not zeroed) */
uint8_t boot_r2 __attribute__((section(".noinit")));
void save_r2(void) __attribute__((naked, used, section(".init0")));
void save_r2(void) { __asm__ __volatile__("sts %0, r2\n" : "=m"(boot_r2) :); }

/* ------------------------------------------------------------------ clock and tach */
ISR(TIMER1_OVF_vect) { t1_overflows++; }

ISR(TIMER1_CAPT_vect) {
  uint16_t icr = ICR1;
  uint8_t pending = (TIFR1 & _BV(TOV1)) != 0;
  core_on_edge(&core, tach_extend(t1_overflows, icr, pending));
}

static uint64_t now_ticks(void) {
  uint8_t sreg = SREG;
  cli();
  uint16_t count = TCNT1;
  uint8_t pending = (TIFR1 & _BV(TOV1)) != 0;
  uint32_t ovf = t1_overflows;
  SREG = sreg;
  return tach_extend(ovf, count, pending);
}

static void timer1_init(void) {
  TCCR1A = 0;
  TCCR1B = _BV(ICNC1) | _BV(ICES1) | _BV(CS11);   /* noise canceller, rising, /8 */
  TIMSK1 = _BV(ICIE1) | _BV(TOIE1);
  DDRB &= (uint8_t)~_BV(PB0);                      /* input, no pull-up: an open-collector
                                                      tach needs its own 4.7 k to 5 V */
}

/* ------------------------------------------------------------------ PWM */
/* Fast PWM on OC2A: high for (OCR2A + 1) of 256 counts. Duty has 16 bits, Timer2 8: the
 * low bits are dithered (each PWM period adds the fraction to an accumulator and carries
 * one count into OCR2A when it overflows). Duty 0 disconnects the pin (fully off); the
 * smallest nonzero duty is 1/256. (Phase-correct mode would halve the frequency at the
 * same resolution, but simavr 1.6 never raises Timer2's overflow in it, so it could not
 * be tested against the real binary.) */
ISR(TIMER2_OVF_vect) {
  uint16_t before = pwm_acc;
  pwm_acc = before + pwm_frac;
  uint8_t carry = pwm_acc < before ? 1 : 0;
  OCR2A = pwm_hi + (pwm_hi < 255 ? carry : 0);
}

void hal_set_output(uint16_t duty, uint8_t direction, uint8_t enabled) {
  if (!enabled) duty = 0;
  /* fraction f = duty/65535 -> OCR2A + 1 = 256 f, in 8.16 fixed point */
  uint32_t scaled = (uint32_t)duty * 256u + (duty >> 8);
  scaled = scaled > 65536u ? scaled - 65536u : 0;
  uint8_t sreg = SREG;
  cli();
  pwm_hi = (uint8_t)(scaled >> 16);
  pwm_frac = (uint16_t)scaled;
  if (duty == 0) { TCCR2A &= (uint8_t)~_BV(COM2A1); PORTB &= (uint8_t)~_BV(PB3); }
  else TCCR2A |= _BV(COM2A1);
  SREG = sreg;
  if (direction) PORTD |= _BV(PD7); else PORTD &= (uint8_t)~_BV(PD7);
  if (enabled) { PORTD |= _BV(PD6); PORTB |= _BV(PB5); }
  else { PORTD &= (uint8_t)~_BV(PD6); PORTB &= (uint8_t)~_BV(PB5); }
}

uint8_t hal_set_pwm_hz(int32_t hz) {
  uint8_t cs;
  switch (hz) {                                     /* 16 MHz / (prescaler * 256) */
    case 62500: cs = _BV(CS20); break;
    case 7812:  cs = _BV(CS21); break;
    case 1953:  cs = _BV(CS21) | _BV(CS20); break;
    case 976:   cs = _BV(CS22); break;
    case 488:   cs = _BV(CS22) | _BV(CS20); break;
    default: return 0;
  }
  uint8_t sreg = SREG;
  cli();
  TCCR2A = (uint8_t)((TCCR2A & _BV(COM2A1)) | _BV(WGM21) | _BV(WGM20));
  TCCR2B = cs;
  TIMSK2 = _BV(TOIE2);
  SREG = sreg;
  return 1;
}

static void outputs_init(void) {
  OCR2A = 0;
  DDRB |= _BV(PB3) | _BV(PB5);
  DDRD |= _BV(PD6) | _BV(PD7);
  DDRD &= (uint8_t)~_BV(PD4);                      /* e-stop: input with pull-up */
  PORTD |= _BV(PD4);
}

/* D4 high: the normally-closed e-stop is open (pressed, or a wire broken) */
static uint8_t estop_open(void) { return (PIND & _BV(PD4)) != 0; }

/* ------------------------------------------------------------------ UART, 250 kbaud */
ISR(USART_RX_vect) {
  uint8_t b = UDR0;
  uint8_t next = (uint8_t)((rx_head + 1u) & (RX_SIZE - 1u));
  if (next != rx_tail) { rx_buf[rx_head] = b; rx_head = next; }  /* full: byte lost, CRC tells */
}

ISR(USART_UDRE_vect) {
  if (tx_head == tx_tail) { UCSR0B &= (uint8_t)~_BV(UDRIE0); return; }
  UDR0 = tx_buf[tx_tail];
  tx_tail = (uint8_t)((tx_tail + 1u) & (TX_SIZE - 1u));
}

uint8_t hal_uart_write(const uint8_t *buf, uint16_t len) {
  uint8_t used = (uint8_t)((tx_head - tx_tail) & (TX_SIZE - 1u));
  if (len > (uint16_t)(TX_SIZE - 1u - used)) return 0;   /* whole frames only */
  for (uint16_t i = 0; i < len; i++) { tx_buf[tx_head] = buf[i]; tx_head = (uint8_t)((tx_head + 1u) & (TX_SIZE - 1u)); }
  UCSR0B |= _BV(UDRIE0);
  return 1;
}

static void uart_init(void) {
  UCSR0A = _BV(U2X0);
  UBRR0 = 7;                                        /* 16 MHz / (8 * 8) = 250000 exactly */
  UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
  UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

/* ------------------------------------------------------------------ stack high-water */
extern uint8_t __heap_start;
#define STACK_PAINT 0xC5

/* runs before main: paint the free RAM between the data and the stack */
void paint_stack(void) __attribute__((naked, used, section(".init3")));
void paint_stack(void) {
  uint8_t *p = &__heap_start;
  while (p < (uint8_t *)SP) *p++ = STACK_PAINT;
}

uint16_t hal_stack_free(void) {
  const uint8_t *p = &__heap_start;
  uint16_t n = 0;
  while (p <= (const uint8_t *)RAMEND && *p == STACK_PAINT) { p++; n++; }
  return n;
}

/* ------------------------------------------------------------------ main */
int main(void) {
  /* MCUSR if it still holds the flags (no bootloader, or one that leaves them, e.g.
   * Optiboot 8 keeps EXTRF after its own watchdog exit), else what Optiboot passed in r2 */
  uint8_t cause = MCUSR;
  if (!cause) cause = boot_r2;
  MCUSR = 0;
  wdt_disable();
  outputs_init();
  timer1_init();
  uart_init();
  core_init(&core, cause);
  wdt_enable(WDTO_120MS);                           /* against hangs: the loop runs in us */
  sei();
  for (;;) {
    wdt_reset();
    uint64_t now = now_ticks();
    while (rx_tail != rx_head) {
      uint8_t b = rx_buf[rx_tail];
      rx_tail = (uint8_t)((rx_tail + 1u) & (RX_SIZE - 1u));
      core_on_byte(&core, b, now);
    }
    core_poll(&core, now, estop_open());
  }
}
