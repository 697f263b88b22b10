// The panda's own safety code (opendbc/safety, exactly as the firmware compiles it) behind a few
// plain-C entry points for ctypes: frames go in as (address, bus, bytes), the microsecond timer
// is set by the caller (pandad's clock), and the state pandad reports comes out through getters.
#include <stdbool.h>
#include <stdint.h>
#include <string.h>

static uint32_t dp_timer_us;
uint32_t microsecond_timer_get(void) { return dp_timer_us; }

#include "opendbc/safety/can.h"
#include "opendbc/safety/safety.h"

static bool dp_packet(CANPacket_t *pkt, uint32_t addr, uint8_t bus, const uint8_t *dat, uint8_t len) {
  int dlc = -1;
  for (int i = 0; i < 16; i++) {
    if (dlc_to_len[i] == len) { dlc = i; break; }
  }
  if ((dlc < 0) || (bus > 7U)) { return false; }
  memset(pkt, 0, sizeof(*pkt));
  pkt->fd = (len > 8U) ? 1U : 0U;
  pkt->bus = bus;
  pkt->data_len_code = (unsigned char)dlc;
  pkt->extended = (addr >= 0x800U) ? 1U : 0U;
  pkt->addr = addr;
  memcpy(pkt->data, dat, len);
  return true;
}

void dp_set_timer(uint32_t t) { dp_timer_us = t; }
int dp_set_safety_hooks(uint16_t mode, uint16_t param) { return set_safety_hooks(mode, param); }

// a frame whose length is no CAN length is invalid to RX and refused by TX
bool dp_rx(uint32_t addr, uint8_t bus, const uint8_t *dat, uint8_t len) {
  CANPacket_t pkt;
  return dp_packet(&pkt, addr, bus, dat, len) && safety_rx_hook(&pkt);
}

// frames read off the bus, in arrival order, each at its own time (`t_us`, the timer's value):
// the RX hook of each, as dp_set_timer then dp_rx would call it; their data are `dat` in a row,
// `len[i]` bytes each. Returns how many the hook judged invalid (a length or bus no CAN frame
// has is invalid).
int dp_rx_batch(int n, const uint32_t *addr, const uint32_t *bus, const uint8_t *dat, const uint32_t *len,
                const uint32_t *t_us) {
  int invalid = 0;
  for (int i = 0; i < n; i++) {
    dp_timer_us = t_us[i];
    bool valid = (len[i] <= 64U) && (bus[i] <= 7U) && dp_rx(addr[i], (uint8_t)bus[i], dat, (uint8_t)len[i]);
    invalid += valid ? 0 : 1;
    dat += len[i];
  }
  return invalid;
}

bool dp_tx(uint32_t addr, uint8_t bus, const uint8_t *dat, uint8_t len) {
  CANPacket_t pkt;
  return dp_packet(&pkt, addr, bus, dat, len) && safety_tx_hook(&pkt);
}

int dp_fwd(int bus, int addr) { return safety_fwd_hook(bus, addr); }

// the panda's 1 Hz tick as far as safety goes (board/main.c): the lagging-message check, then
// the counter the relay-malfunction check waits on
void dp_tick(void) {
  safety_tick(&current_safety_config);
  safety_mode_cnt += 1U;
}

bool dp_controls_allowed(void) { return controls_allowed; }
void dp_set_controls_allowed(bool allowed) { controls_allowed = allowed; }
bool dp_relay_malfunction(void) { return relay_malfunction; }
bool dp_rx_checks_invalid(void) { return safety_rx_checks_invalid; }
uint16_t dp_safety_mode(void) { return current_safety_mode; }
uint32_t dp_heartbeat_engaged_mismatches(void) { return heartbeat_engaged_mismatches; }
void dp_set_heartbeat_engaged_mismatches(uint32_t n) { heartbeat_engaged_mismatches = n; }
