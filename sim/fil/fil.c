/* Firmware-in-the-loop core: the real rig ELF in simavr, driven from Python via ctypes.
 *
 * Python owns time: it calls fil_run_until(cycle) in small slices, feeds UART bytes in,
 * drains UART bytes out, schedules tach pin edges at exact cycles, and reads the PWM the
 * firmware applies. Nothing here blocks or drops: UART input waits in our queue while the
 * simulated UART says XOFF, output accumulates until Python drains it (Python freezes
 * simulated time while the pty's reader is not reading: that is the back-pressure).
 *
 * Besides the tach (PB0/ICP1) it drives the e-stop input (PD4: low = switch closed, the
 * default; high = open = stop) and can reset the MCU as the reset pin / USB DTR would
 * (MCUSR then holds EXTRF). It records the cycle of the last change of the PWM pin (PB3)
 * and of the driver enable (PD6), for latency measurements.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_irq.h>
#include <simavr/sim_io.h>
#include <simavr/avr_uart.h>
#include <simavr/avr_ioport.h>
#include <simavr/avr_timer.h>

#define QSIZE 65536u            /* power of two */
#define MAX_EVENTS 4096u

typedef struct { uint8_t buf[QSIZE]; uint32_t head, tail; } queue_t;

typedef struct { avr_cycle_count_t when; uint8_t level; } pin_event_t;

typedef struct fil {
  avr_t *avr;
  queue_t rx, tx;               /* rx: to the firmware; tx: from it */
  int xoff;
  avr_irq_t *uart_in, *icp_pin, *estop_pin;
  uint8_t icp_level, estop_level;   /* what we drive on PB0 and PD4 */
  avr_cycle_count_t pwm_pin_changed, enable_changed;
  uint8_t enable_level;
  pin_event_t events[MAX_EVENTS];
  uint32_t n_events;
  /* PWM: time-weighted OCR2A and OC2A pin level since the last read */
  uint32_t ocr;
  avr_cycle_count_t ocr_since, meas_start;
  double ocr_weighted;
  uint8_t pin_level;
  avr_cycle_count_t pin_since;
  double pin_high;
  avr_cycle_count_t burst_limit;  /* simavr's own run_cycle_limit */
} fil_t;

static int q_put(queue_t *q, uint8_t b) {
  uint32_t next = (q->head + 1) & (QSIZE - 1);
  if (next == q->tail) return 0;
  q->buf[q->head] = b; q->head = next; return 1;
}
static int q_get(queue_t *q, uint8_t *b) {
  if (q->tail == q->head) return 0;
  *b = q->buf[q->tail]; q->tail = (q->tail + 1) & (QSIZE - 1); return 1;
}

static void pump_rx(fil_t *f) {
  uint8_t b;
  while (!f->xoff && q_get(&f->rx, &b)) avr_raise_irq(f->uart_in, b);
}
static void on_xon(avr_irq_t *irq, uint32_t v, void *p) { (void)irq; (void)v; fil_t *f = p; f->xoff = 0; pump_rx(f); }
static void on_xoff(avr_irq_t *irq, uint32_t v, void *p) { (void)irq; (void)v; ((fil_t *)p)->xoff = 1; }
static void on_uart_out(avr_irq_t *irq, uint32_t v, void *p) { (void)irq; q_put(&((fil_t *)p)->tx, (uint8_t)v); }

static void on_ocr(avr_irq_t *irq, uint32_t v, void *p) {
  (void)irq; fil_t *f = p;
  avr_cycle_count_t now = f->avr->cycle;
  f->ocr_weighted += (double)f->ocr * (double)(now - f->ocr_since);
  f->ocr = v; f->ocr_since = now;
}
static void on_pwm_pin(avr_irq_t *irq, uint32_t v, void *p) {
  (void)irq; fil_t *f = p;
  avr_cycle_count_t now = f->avr->cycle;
  if (f->pin_level) f->pin_high += (double)(now - f->pin_since);
  if (f->pin_level != (v ? 1 : 0)) f->pwm_pin_changed = now;
  f->pin_level = v ? 1 : 0; f->pin_since = now;
}
static void on_enable_pin(avr_irq_t *irq, uint32_t v, void *p) {
  (void)irq; fil_t *f = p;
  if (f->enable_level != (v ? 1 : 0)) f->enable_changed = f->avr->cycle;
  f->enable_level = v ? 1 : 0;
}
/* The e-stop wire's level on PD4, as an "external" level of the port: simavr then gives an
 * input pin that level whatever the firmware writes to its PORT bit (its pull-up, which
 * would otherwise read back as an open e-stop). */
static void put_estop_level(fil_t *f) {
  avr_ioport_external_t ext = { .name = 'D', .mask = 1u << 4, .value = (unsigned)f->estop_level << 4 };
  avr_ioctl(f->avr, AVR_IOCTL_IOPORT_SET_EXTERNAL('D'), &ext);
  avr_raise_irq(f->estop_pin, f->estop_level);
  /* the raise is filtered when the IRQ already holds that value (e.g. after avr_reset
   * cleared PIND under it): put the level in PIND (0x29 on the ATmega328P) as well */
  uint8_t *pind = &f->avr->data[0x29];
  *pind = (uint8_t)((*pind & ~(1u << 4)) | ((unsigned)f->estop_level << 4));
}

static void drive_inputs(fil_t *f) {
  avr_raise_irq(f->icp_pin, f->icp_level);
  put_estop_level(f);
}

fil_t *fil_new(const char *elf_path, uint32_t frequency) {
  elf_firmware_t fw;
  memset(&fw, 0, sizeof fw);
  if (elf_read_firmware(elf_path, &fw) != 0) return NULL;
  strcpy(fw.mmcu, "atmega328p");
  fw.frequency = frequency;
  avr_t *avr = avr_make_mcu_by_name(fw.mmcu);
  if (!avr) return NULL;
  avr_init(avr);
  avr_load_firmware(avr, &fw);
  fil_t *f = calloc(1, sizeof *f);
  f->avr = avr;
  f->burst_limit = avr->run_cycle_limit ? avr->run_cycle_limit : 1024;
  avr->log = 0;
  uint32_t flags = 0;
  avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
  flags &= ~AVR_UART_FLAG_STDIO;     /* bytes are ours, not simavr's console */
  avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
  f->uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), on_uart_out, f);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), on_xon, f);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), on_xoff, f);
  f->icp_pin = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), IOPORT_IRQ_PIN0);
  f->estop_pin = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), IOPORT_IRQ_PIN4);
  f->icp_level = 0;                 /* the tach output idles low and pulses high */
  f->estop_level = 0;               /* the e-stop switch is closed: D4 pulled to GND */
  drive_inputs(f);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), IOPORT_IRQ_PIN6), on_enable_pin, f);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('2'), TIMER_IRQ_OUT_PWM0), on_ocr, f);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), IOPORT_IRQ_PIN3), on_pwm_pin, f);
  return f;
}

void fil_free(fil_t *f) {
  if (!f) return;
  avr_terminate(f->avr);
  free(f);
}

uint64_t fil_cycle(fil_t *f) { return f->avr->cycle; }

/* Run until the cycle counter reaches `cycle`, driving the capture pin at the exact
 * instruction boundary of each pending event on the way. (Events are applied here rather
 * than from simavr cycle timers: timers registered shortly ahead were seen firing up to
 * ~600 cycles late.) Returns the CPU state (see sim_avr.h). */
int fil_run_until(fil_t *f, uint64_t cycle) {
  int state = f->avr->state;
  uint32_t done = 0;
  while (f->avr->cycle < cycle) {
    while (done < f->n_events && f->events[done].when <= f->avr->cycle) {
      f->icp_level = f->events[done].level;
      avr_raise_irq(f->icp_pin, f->icp_level);
      done++;
    }
    /* simavr runs bursts of instructions between timer checks; bound the burst so we
     * stop at the next pin event and at `cycle` instead of hundreds of cycles past them */
    uint64_t target = done < f->n_events && f->events[done].when < cycle ? f->events[done].when : cycle;
    uint64_t left = target > f->avr->cycle ? target - f->avr->cycle : 1;
    f->avr->run_cycle_limit = left < f->burst_limit ? left : f->burst_limit;
    state = avr_run(f->avr);
    if (state == cpu_Done || state == cpu_Crashed) break;
  }
  while (done < f->n_events && f->events[done].when <= f->avr->cycle) {
    f->icp_level = f->events[done].level;
    avr_raise_irq(f->icp_pin, f->icp_level);
    done++;
  }
  memmove(f->events, f->events + done, (f->n_events - done) * sizeof(pin_event_t));
  f->n_events -= done;
  return state;
}

int fil_uart_put(fil_t *f, const uint8_t *buf, int n) {
  int i = 0;
  while (i < n && q_put(&f->rx, buf[i])) i++;
  pump_rx(f);
  return i;
}

int fil_uart_get(fil_t *f, uint8_t *buf, int max) {
  int i = 0;
  while (i < max && q_get(&f->tx, &buf[i])) i++;
  return i;
}

/* Drive the capture pin to `level` at absolute `cycle` (events must come in time order). */
int fil_pin_event(fil_t *f, uint64_t cycle, int level) {
  if (f->n_events >= MAX_EVENTS) return 0;
  f->events[f->n_events].when = cycle;
  f->events[f->n_events].level = (uint8_t)level;
  f->n_events++;
  return 1;
}

/* Mean OCR2A (0..255) and mean OC2A pin level (0..1) since the last call. */
void fil_pwm_mean(fil_t *f, double *ocr_mean, double *pin_mean) {
  avr_cycle_count_t now = f->avr->cycle;
  double span = (double)(now - f->meas_start);
  f->ocr_weighted += (double)f->ocr * (double)(now - f->ocr_since);
  if (f->pin_level) f->pin_high += (double)(now - f->pin_since);
  *ocr_mean = span > 0 ? f->ocr_weighted / span : (double)f->ocr;
  *pin_mean = span > 0 ? f->pin_high / span : (double)f->pin_level;
  f->ocr_weighted = 0; f->pin_high = 0;
  f->ocr_since = f->pin_since = f->meas_start = now;
}

uint8_t fil_read_data(fil_t *f, uint16_t addr) { return f->avr->data[addr]; }

/* The e-stop input from now on: 1 = open (pin high), 0 = closed (pin low). */
void fil_set_estop(fil_t *f, int open) {
  f->estop_level = open ? 1 : 0;
  put_estop_level(f);
}

/* Cycle of the last change of the PWM pin (which=0) or the driver enable (which=1). */
uint64_t fil_last_change(fil_t *f, int which) { return which ? f->enable_changed : f->pwm_pin_changed; }

/* An external reset (reset pin, USB DTR): the core and its peripherals restart, RAM is
 * cleared, MCUSR reads EXTRF; the cycle counter (simulated time) goes on, and so do the
 * levels we drive on the inputs. */
void fil_reset(fil_t *f) {
  double ocr, pin;
  fil_pwm_mean(f, &ocr, &pin);      /* close the PWM accounting at the old levels */
  avr_reset(f->avr);
  avr_t *avr = f->avr;
  avr->data[avr->reset_flags.extrf.reg] |= (uint8_t)(1u << avr->reset_flags.extrf.bit);
  f->ocr = 0; f->pin_level = 0; f->enable_level = 0;
  f->pwm_pin_changed = f->enable_changed = avr->cycle;
  f->xoff = 0;
  drive_inputs(f);
  pump_rx(f);
}
