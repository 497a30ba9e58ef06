/* Build-time facts of the rig firmware: version, defaults, limits. */
#ifndef RIG_CONFIG_H
#define RIG_CONFIG_H

#define RIG_FW_MAJOR 0
#define RIG_FW_MINOR 2
#define RIG_FW_PATCH 0
#define RIG_DIALECT 2               /* must match RIG_DIALECT_VERSION_CURRENT in rigd.xml */

#define RIG_SYSID 1
#define RIG_COMPID 1

#define TICKS_PER_US 2u             /* Timer1 at F_CPU/8 = 2 MHz: 0.5 us ticks */

#define DEF_WATCHDOG_MS 250
#define DEF_TELEMETRY_HZ 100
#define DEF_MIN_EDGE_US 200
#define DEF_MAX_DUTY 65535u
#define DEF_PWM_HZ 62500            /* fast PWM, no prescaler: above hearing */
#define DEF_MARKERS 1
#define DEF_OVERSPEED_US 10000      /* one marker: 628 rad/s; rigd pushes its own at every arm */
#define OVERSPEED_US_MAX 2000000L   /* 2 s: one marker at 3.1 rad/s */
#define DEF_TACH_LOSS_MS 2000       /* duty above break-away and no edge this long: FAILSAFE */
#define DEF_BREAKAWAY_DUTY 13107u   /* 0.2; rigd pushes its model's at every arm */
#define TACH_LOSS_MS_MAX 10000

/* reset_cause bits (MCUSR): telemetry reports them as found at boot */
#define RIG_RESET_POWER_ON 1
#define RIG_RESET_EXTERNAL 2
#define RIG_RESET_BROWN_OUT 4
#define RIG_RESET_WATCHDOG 8

#define FAILSAFE_RAMP_MS 100        /* full scale to zero when the PC goes silent */
#define ESTOP_DEBOUNCE_US 200       /* the e-stop input must hold a new level this long */

/* MAVLink on a 2 KB part: one channel, short frames, no signing (see design notes). */
#define MAVLINK_COMM_NUM_BUFFERS 1
#define MAVLINK_MAX_PAYLOAD_LEN 40
#define MAVLINK_NO_SIGN_PACKET
#define MAVLINK_NO_SIGNATURE_CHECK

#endif
