/* Executed aarch64 instructions per guest function, for qemu-user's plugin API v1 (QEMU 7.2).
   At translation each block is charged to the ELF symbol holding its first instruction (blocks end
   at branches, so a block rarely spans two functions); at exit one line per symbol is printed:
     sym INSNS SDOT FMLA NAME
   SDOT/UDOT and FMLA are recognised by their encodings, as in ../shared/tools/qemu-insn.
   With the plugin argument `blocks=on` the key is the block's start address instead, printed as
   `0x...` in place of the name (for reading one function's hot loops against objdump).
   Only the declarations this file uses are written here, from the public plugin API. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <stdbool.h>

typedef uint64_t qemu_plugin_id_t;
struct qemu_plugin_tb;
struct qemu_plugin_insn;
typedef struct qemu_info_t qemu_info_t;
enum qemu_plugin_op { QEMU_PLUGIN_INLINE_ADD_U64 };
typedef void (*tb_trans_cb)(qemu_plugin_id_t, struct qemu_plugin_tb *);
typedef void (*udata_cb)(qemu_plugin_id_t, void *);
void qemu_plugin_register_vcpu_tb_trans_cb(qemu_plugin_id_t, tb_trans_cb);
size_t qemu_plugin_tb_n_insns(const struct qemu_plugin_tb *);
struct qemu_plugin_insn *qemu_plugin_tb_get_insn(const struct qemu_plugin_tb *, size_t);
const void *qemu_plugin_insn_data(const struct qemu_plugin_insn *);
size_t qemu_plugin_insn_size(const struct qemu_plugin_insn *);
const char *qemu_plugin_insn_symbol(const struct qemu_plugin_insn *);
uint64_t qemu_plugin_tb_vaddr(const struct qemu_plugin_tb *);
void qemu_plugin_register_vcpu_tb_exec_inline(struct qemu_plugin_tb *, enum qemu_plugin_op, void *, uint64_t);
void qemu_plugin_register_vcpu_insn_exec_inline(struct qemu_plugin_insn *, enum qemu_plugin_op, void *, uint64_t);
void qemu_plugin_register_atexit_cb(qemu_plugin_id_t, udata_cb, void *);
void qemu_plugin_outs(const char *);

__attribute__((visibility("default"))) int qemu_plugin_version = 1;

/* One counter set per symbol name. Names come from qemu's symbol table and live as long as the
   process, so the pointer identifies the symbol; an open-addressing table keyed by it. */
struct counters { const char *name; uint64_t key, insns, dot, fmla; };
#define SLOTS (1u << 16)
static struct counters table[SLOTS];
static struct counters unknown = { "?", 0, 0, 0, 0 };
static bool by_block;

/* `key` is the name's address, or the block's start address with blocks=on. */
static struct counters *slot_for(const char *name, uint64_t key) {
  if (!key) return &unknown;
  uint64_t h = key * 0x9E3779B97F4A7C15ull;
  for (uint32_t i = 0; i < SLOTS; i++) {
    struct counters *c = &table[((uint32_t)(h >> 48) + i) & (SLOTS - 1)];
    if (c->key == key) return c;
    if (!c->key) { c->key = key; c->name = name; return c; }
  }
  return &unknown; /* table full: charged to "?" and visible as such */
}

static void trans(qemu_plugin_id_t id, struct qemu_plugin_tb *tb) {
  size_t n = qemu_plugin_tb_n_insns(tb);
  if (n == 0) return;
  const char *name = qemu_plugin_insn_symbol(qemu_plugin_tb_get_insn(tb, 0));
  struct counters *c = by_block ? slot_for(NULL, qemu_plugin_tb_vaddr(tb))
                                : slot_for(name, (uint64_t)(uintptr_t)name);
  qemu_plugin_register_vcpu_tb_exec_inline(tb, QEMU_PLUGIN_INLINE_ADD_U64, &c->insns, n);
  for (size_t i = 0; i < n; i++) {
    struct qemu_plugin_insn *in = qemu_plugin_tb_get_insn(tb, i);
    if (qemu_plugin_insn_size(in) != 4) continue;
    uint32_t w;
    memcpy(&w, qemu_plugin_insn_data(in), 4);
    bool dot = (w & 0x9fe0fc00u) == 0x0e809400u || (w & 0x9fc0f400u) == 0x0f80e000u;
    bool fmla = (w & 0xbfa0fc00u) == 0x0e20cc00u || (w & 0xbf80f400u) == 0x0f801000u;
    if (dot) qemu_plugin_register_vcpu_insn_exec_inline(in, QEMU_PLUGIN_INLINE_ADD_U64, &c->dot, 1);
    if (fmla) qemu_plugin_register_vcpu_insn_exec_inline(in, QEMU_PLUGIN_INLINE_ADD_U64, &c->fmla, 1);
  }
}

static void report(const struct counters *c) {
  char line[4096], address[32];
  const char *name = c->name;
  if (by_block && c != &unknown) {
    snprintf(address, sizeof address, "0x%llx", (unsigned long long)c->key);
    name = address;
  }
  snprintf(line, sizeof line, "sym %llu %llu %llu %s\n", (unsigned long long)c->insns,
           (unsigned long long)c->dot, (unsigned long long)c->fmla, name);
  qemu_plugin_outs(line);
}

static void done(qemu_plugin_id_t id, void *p) {
  for (uint32_t i = 0; i < SLOTS; i++)
    if (table[i].key && table[i].insns) report(&table[i]);
  if (unknown.insns) report(&unknown);
}

__attribute__((visibility("default"))) int qemu_plugin_install(qemu_plugin_id_t id, const qemu_info_t *info,
                                                               int argc, char **argv) {
  for (int i = 0; i < argc; i++)
    if (strcmp(argv[i], "blocks=on") == 0) by_block = true;
  qemu_plugin_register_vcpu_tb_trans_cb(id, trans);
  qemu_plugin_register_atexit_cb(id, done, NULL);
  return 0;
}
