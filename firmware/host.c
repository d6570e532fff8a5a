/* Accessors for the host build only (the shared library the emulator loads with ctypes):
 * the emulator reads the core's state through these instead of mirroring fw_state's layout. */
#include "fw.h"

size_t fw_host_sizeof(void) { return sizeof(fw_state); }
size_t fw_host_config_sizeof(void) { return sizeof(fw_config); }
size_t fw_host_hal_sizeof(void) { return sizeof(fw_hal); }
uint8_t fw_host_mode(const fw_state *fw) { return fw->mode; }
uint32_t fw_host_last_command_id(const fw_state *fw) { return fw->last_command_id; }
uint32_t fw_host_collisions_seen(const fw_state *fw) { return fw->collisions_seen; }
uint32_t fw_host_owner(const fw_state *fw) { return fw->owner; }
uint16_t fw_host_refused(const fw_state *fw) { return fw->refused; }
bool fw_host_estop(const fw_state *fw) { return fw->estop; }
bool fw_host_signing(const fw_state *fw) { return fw->signing; }
void fw_host_drive(const fw_state *fw, double *speed, double *curvature) {
    *speed = fw->speed;
    *curvature = fw->curvature;
}
/* the receiving link's counters, in the order of fw_link_stats */
void fw_host_stats(const fw_state *fw, uint32_t out[11]) {
    const fw_link_stats *s = &fw->dec.stats;
    out[0] = s->frames;
    out[1] = s->crc_errors;
    out[2] = s->malformed;
    out[3] = s->unsigned_frames;
    out[4] = s->bad_signature;
    out[5] = s->replayed;
    out[6] = s->stale;
    out[7] = s->lost;
    out[8] = s->duplicated;
    out[9] = s->reordered;
    out[10] = s->restarts;
}
