/* The broker of one ddmr_socket CAN channel, in C: a port of broker.py.
 *
 * Same wire protocol, same behaviour, line for line (see broker.py for the
 * design; the function names below are broker.py's method names). The C
 * version exists because the broker sits on every frame's path twice per
 * round trip: in Python its per-record cost is most of the bus's latency and
 * it takes CPU from the runner and the controller on a small machine.
 *
 *     ddmr-canbus-broker /path/to/channel
 *
 * Build with hil/canbus/broker_build.py, never by hand: the wire constants
 * (WIRE_*) come from broker.py as -D defines, so broker.py stays the one
 * source of truth; broker_build.py also checks that broker.py's struct layouts
 * are the ones this file packs (FRAME "<dHBBI64s", STAMP "<dH", HELLO
 * "<8sHB", WELCOME "<8sHHI"). POSIX + Linux epoll/accept4, libc only.
 *
 * Where C differs from Python, a comment says so and why. Errors Python would
 * not catch (its broker then dies with a traceback, exit status 1, socket
 * file left behind for the next node to replace) end this one the same way:
 * die() prints to stderr (/dev/null once detached) and exits with status 1.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <signal.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/epoll.h>
#include <sys/file.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/types.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

#if !defined(WIRE_FRAME_SIZE) || !defined(WIRE_MAX_FRAMES_PER_RECORD) || !defined(WIRE_MAGIC_BYTES) ||   \
    !defined(WIRE_VERSION) || !defined(WIRE_HELLO_SIZE) || !defined(WIRE_WELCOME_SIZE) ||                \
    !defined(WIRE_STAMP_SIZE) || !defined(WIRE_HELLO_ECHO_OWN) || !defined(WIRE_HELLO_SEND_ONLY) ||      \
    !defined(WIRE_SOCKET_BUFFER) || !defined(WIRE_HELLO_PEERS) || !defined(WIRE_HELLO_CLAIM) ||          \
    !defined(WIRE_NAME_SIZE) || !defined(WIRE_PEER_SIZE) || !defined(WIRE_PEER_MAGIC_BYTES) ||            \
    !defined(WIRE_LISTEN_BACKLOG) || !defined(WIRE_EXIT_RETRY_MS)
#error "build with hil/canbus/broker_build.py: the wire constants (WIRE_*) come from broker.py"
#endif

#define FRAME_SIZE WIRE_FRAME_SIZE
#define MAX_RECORD (WIRE_FRAME_SIZE * WIRE_MAX_FRAMES_PER_RECORD)
static const unsigned char MAGIC[] = {WIRE_MAGIC_BYTES};
static const unsigned char PEER_MAGIC[] = {WIRE_PEER_MAGIC_BYTES};
#define MAGIC_SIZE 8
#define NAME_SIZE WIRE_NAME_SIZE

/* The layouts packed below; broker_build.py refuses to build if broker.py's differ. */
_Static_assert(sizeof MAGIC == MAGIC_SIZE, "MAGIC is 8 bytes (HELLO/WELCOME '8s')");
_Static_assert(WIRE_HELLO_SIZE == MAGIC_SIZE + 2 + 1, "HELLO is <8sHB: magic, version, flags");
_Static_assert(WIRE_WELCOME_SIZE == MAGIC_SIZE + 2 + 2 + 4, "WELCOME is <8sHHI: magic, version, node id, pid");
_Static_assert(WIRE_STAMP_SIZE == 8 + 2, "STAMP is <dH: timestamp, origin");
_Static_assert(sizeof PEER_MAGIC == MAGIC_SIZE, "PEER_MAGIC is 8 bytes (PEER '8s')");
_Static_assert(WIRE_NAME_SIZE == 32, "HELLO_NAME is <32s");
_Static_assert(WIRE_PEER_SIZE == MAGIC_SIZE + 2 + 4 + NAME_SIZE, "PEER is <8sHI32s: magic, node id, pid, name");
_Static_assert(WIRE_FRAME_SIZE == 8 + 2 + 1 + 1 + 4 + 64, "FRAME is <dHBBI64s");
_Static_assert(sizeof(double) == 8, "the bus time is an IEEE 754 binary64 ('d')");

/* Python's epoll.poll() default maxevents (FD_SETSIZE - 1): the same batches of events. */
#define MAX_EVENTS 1023

struct node {
    int fd;
    uint16_t node_id;
    bool echo;
    bool send_only; /* the node never reads: forward nothing to it, so it cannot hold the bus */
    bool joined;    /* HELLO received, WELCOME sent */
    bool can_write; /* false once a send failed with EPIPE: keep reading until EOF */
    bool pending;   /* a record that did not fit in its socket buffer is parked in pending_buf */
    bool claim;     /* HELLO_CLAIM: the name is exclusive on the channel */
    bool peers;     /* HELLO_PEERS: send it a PEER record for each node */
    uint32_t pid;   /* SO_PEERCRED at accept (0 if unknown) */
    unsigned char name[NAME_SIZE]; /* HELLO_NAME, NUL padded */
    size_t pending_len;
    unsigned char *pending_buf; /* MAX_RECORD bytes, allocated the first time the node is congested */
};

/* A growable array of node pointers (Python's lists and the dict's insertion order). */
struct node_list {
    struct node **items;
    size_t len, cap;
};

static const char *chan_path; /* the socket file; read by the SIGTERM handler */
static ino_t chan_ino;        /* its inode when we bound it: never remove someone else's file */
static int listener_fd = -1;
static int dir_fd = -1;
static int ep_in = -1, ep_out = -1;

static struct node **by_fd; /* Python's self.nodes: fd -> node */
static size_t by_fd_cap;
static size_t n_nodes;
static struct node_list order;     /* every node, in accept order (the dict's iteration order) */
static struct node_list receivers; /* joined nodes we can write to, in that order */
static struct node_list congested; /* nodes with a parked record */
static uint16_t next_id = 1;
static unsigned char buf[MAX_RECORD];

static void die(const char *what) {
    fprintf(stderr, "ddmr-canbus-broker: %s: %s\n", what, strerror(errno));
    exit(1);
}

static void *xrealloc(void *p, size_t n) {
    void *q = realloc(p, n);
    if (!q) {
        errno = ENOMEM;
        die("out of memory"); /* Python: MemoryError, uncaught */
    }
    return q;
}

static void list_push(struct node_list *l, struct node *n) {
    if (l->len == l->cap) {
        l->cap = l->cap ? 2 * l->cap : 16;
        l->items = xrealloc(l->items, l->cap * sizeof *l->items);
    }
    l->items[l->len++] = n;
}

static void list_remove(struct node_list *l, struct node *n) {
    for (size_t i = 0; i < l->len; i++) {
        if (l->items[i] == n) {
            memmove(&l->items[i], &l->items[i + 1], (l->len - i - 1) * sizeof *l->items);
            l->len--;
            return;
        }
    }
}

static struct node *node_of(int fd) {
    return fd >= 0 && (size_t)fd < by_fd_cap ? by_fd[fd] : NULL;
}

/* Little-endian packing, as struct's '<' (explicit, so the host's byte order does not matter). */
static void put_le16(unsigned char *p, uint16_t v) {
    p[0] = (unsigned char)v;
    p[1] = (unsigned char)(v >> 8);
}

static void put_le32(unsigned char *p, uint32_t v) {
    for (int i = 0; i < 4; i++) p[i] = (unsigned char)(v >> (8 * i));
}

static void put_le64(unsigned char *p, uint64_t v) {
    for (int i = 0; i < 8; i++) p[i] = (unsigned char)(v >> (8 * i));
}

static uint16_t get_le16(const unsigned char *p) {
    return (uint16_t)(p[0] | (p[1] << 8));
}

/* time.time(), bit for bit: CPython reads CLOCK_REALTIME as integer nanoseconds and
 * divides by 1e9 as a double (_PyTime_AsSecondsDouble). The bus time is wall-clock time,
 * so that frames of both brokers compare with time.time() in the nodes. */
static double bus_time(void) {
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    int64_t ns = (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
    if (ns % 1000000000 == 0) return (double)(ns / 1000000000);
    return (double)ns / 1e9;
}

/* STAMP.pack_into(buf, off, now, node_id) */
static void stamp(unsigned char *frame, double now, uint16_t node_id) {
    uint64_t bits;
    memcpy(&bits, &now, sizeof bits);
    put_le64(frame, bits);
    put_le16(frame + 8, node_id);
}

/* Python's BlockingIOError: the errnos it maps there. */
static bool would_block(int e) {
    return e == EAGAIN || e == EWOULDBLOCK || e == EALREADY || e == EINPROGRESS;
}

enum send_result { SENT, BLOCKED, FAILED };

/* sock.send(record, MSG_DONTWAIT | MSG_NOSIGNAL); EINTR is retried, as Python does (PEP 475). */
static enum send_result send_record(int fd, const void *record, size_t n) {
    for (;;) {
        if (send(fd, record, n, MSG_DONTWAIT | MSG_NOSIGNAL) >= 0) return SENT;
        if (errno == EINTR) continue;
        return would_block(errno) ? BLOCKED : FAILED;
    }
}

/* -- membership ---------------------------------------------------------- */
static void add_node(int fd) {
    if ((size_t)fd >= by_fd_cap) {
        size_t cap = by_fd_cap ? by_fd_cap : 64;
        while (cap <= (size_t)fd) cap *= 2;
        by_fd = xrealloc(by_fd, cap * sizeof *by_fd);
        memset(by_fd + by_fd_cap, 0, (cap - by_fd_cap) * sizeof *by_fd);
        by_fd_cap = cap;
    }
    struct node *node = calloc(1, sizeof *node);
    if (!node) die("out of memory");
    node->fd = fd;
    node->can_write = true;
    by_fd[fd] = node;
    n_nodes++;
    list_push(&order, node);
    struct epoll_event ev = {.events = EPOLLIN, .data.fd = fd};
    if (epoll_ctl(ep_in, EPOLL_CTL_ADD, fd, &ev) < 0) die("epoll_ctl(ADD) of a node");
}

static int accept_all(void) {
    int accepted = 0;
    for (;;) {
        /* accept4: the socket comes non-blocking (Python: accept, then setblocking(False)). */
        int fd = accept4(listener_fd, NULL, NULL, SOCK_NONBLOCK | SOCK_CLOEXEC);
        if (fd < 0) {
            if (would_block(errno) || errno == EINTR) return accepted;
            if (errno == EMFILE || errno == ENFILE || errno == ENOBUFS || errno == ENOMEM)
                return accepted; /* leave it queued and retry later */
            die("accept");
        }
        int size = WIRE_SOCKET_BUFFER;
        (void)setsockopt(fd, SOL_SOCKET, SO_SNDBUF, &size, sizeof size); /* the kernel may cap it */
        add_node(fd);
        struct ucred cred;
        socklen_t cred_len = sizeof cred;
        node_of(fd)->pid = getsockopt(fd, SOL_SOCKET, SO_PEERCRED, &cred, &cred_len) == 0 ? (uint32_t)cred.pid : 0;
        accepted++;
    }
}

static bool id_used(uint16_t id) {
    for (size_t i = 0; i < order.len; i++)
        if (order.items[i]->node_id == id) return true;
    return false;
}

static uint16_t new_id(void) {
    while (next_id == 0 || id_used(next_id)) next_id = (uint16_t)(next_id + 1);
    uint16_t nid = next_id;
    next_id = (uint16_t)(next_id + 1); /* & 0xFFFF: uint16_t wraps by itself */
    return nid;
}

static void rebuild(void) {
    receivers.len = 0;
    for (size_t i = 0; i < order.len; i++) {
        struct node *n = order.items[i];
        if (n->joined && n->can_write && !n->send_only) list_push(&receivers, n);
    }
}

static void drop(struct node *node) {
    if (node_of(node->fd) != node) return;
    by_fd[node->fd] = NULL;
    n_nodes--;
    (void)epoll_ctl(ep_in, EPOLL_CTL_DEL, node->fd, NULL);
    (void)epoll_ctl(ep_out, EPOLL_CTL_DEL, node->fd, NULL);
    close(node->fd);
    list_remove(&order, node);
    /* Python leaves a dropped node in no list either (a drop never happens while records are
     * parked); C removes it from congested too, as a freed node must never be reached. */
    list_remove(&congested, node);
    free(node->pending_buf);
    free(node);
    rebuild();
}

static bool send_all(int fd, const void *p, size_t n) { /* a blocking-style send; EAGAIN is a failure */
    ssize_t r;
    do {
        r = send(fd, p, n, MSG_NOSIGNAL);
    } while (r < 0 && errno == EINTR);
    return r >= 0;
}

static void pack_welcome(unsigned char *welcome, uint16_t node_id, uint32_t pid) {
    memcpy(welcome, MAGIC, MAGIC_SIZE);
    put_le16(welcome + MAGIC_SIZE, WIRE_VERSION);
    put_le16(welcome + MAGIC_SIZE + 2, node_id);
    put_le32(welcome + MAGIC_SIZE + 4, pid);
}

static void pack_peer(unsigned char *rec, const struct node *n) {
    memcpy(rec, PEER_MAGIC, MAGIC_SIZE);
    put_le16(rec + MAGIC_SIZE, n->node_id);
    put_le32(rec + MAGIC_SIZE + 2, n->pid);
    memcpy(rec + MAGIC_SIZE + 6, n->name, NAME_SIZE);
}

static void park(struct node *node, size_t n);

/* Tell the nodes that asked who has joined, before any frame of it (parked if need be). */
static void announce(struct node *node) {
    unsigned char rec[WIRE_PEER_SIZE];
    pack_peer(rec, node);
    bool lost = false;
    for (size_t i = 0; i < receivers.len; i++) {
        struct node *other = receivers.items[i];
        if (other == node || !other->peers) continue;
        switch (send_record(other->fd, rec, sizeof rec)) {
        case SENT: break;
        case BLOCKED:
            memcpy(buf, rec, sizeof rec); /* park copies from buf, as read_node's records */
            park(other, sizeof rec);
            break;
        case FAILED:
            other->can_write = false;
            other->pending = false;
            lost = true;
            break;
        }
    }
    if (lost) rebuild();
    for (size_t i = 0; i < congested.len; i++) {
        struct epoll_event ev = {.events = EPOLLOUT, .data.fd = congested.items[i]->fd};
        if (epoll_ctl(ep_out, EPOLL_CTL_ADD, ev.data.fd, &ev) < 0) die("epoll_ctl(ADD) of a congested node");
    }
}

static void hello(struct node *node, size_t n) {
    if ((n != WIRE_HELLO_SIZE && n != WIRE_HELLO_SIZE + NAME_SIZE) || memcmp(buf, MAGIC, MAGIC_SIZE) != 0 ||
        get_le16(buf + MAGIC_SIZE) != WIRE_VERSION) {
        drop(node);
        return;
    }
    uint8_t flags = buf[MAGIC_SIZE + 2];
    if (n > WIRE_HELLO_SIZE) memcpy(node->name, buf + WIRE_HELLO_SIZE, NAME_SIZE);
    node->claim = (flags & WIRE_HELLO_CLAIM) != 0;
    unsigned char welcome[WIRE_WELCOME_SIZE];
    if (node->claim) {
        for (size_t i = 0; i < order.len; i++) {
            struct node *o = order.items[i];
            if (o->joined && o->claim && memcmp(o->name, node->name, NAME_SIZE) == 0) {
                pack_welcome(welcome, 0, o->pid); /* refused: node id 0, and who holds the name */
                (void)send_all(node->fd, welcome, sizeof welcome);
                drop(node);
                return;
            }
        }
    }
    node->node_id = new_id();
    node->send_only = (flags & WIRE_HELLO_SEND_ONLY) != 0;
    node->echo = (flags & WIRE_HELLO_ECHO_OWN) != 0 && !node->send_only;
    node->peers = (flags & WIRE_HELLO_PEERS) != 0 && !node->send_only;
    pack_welcome(welcome, node->node_id, (uint32_t)getpid());
    /* any OSError, EAGAIN included (the socket is non-blocking), drops the node */
    if (!send_all(node->fd, welcome, sizeof welcome)) {
        drop(node);
        return;
    }
    if (node->peers) { /* who is here already (itself included) */
        unsigned char rec[WIRE_PEER_SIZE];
        for (size_t i = 0; i < order.len; i++) {
            struct node *o = order.items[i];
            if (!o->joined && o != node) continue;
            pack_peer(rec, o);
            if (!send_all(node->fd, rec, sizeof rec)) {
                drop(node);
                return;
            }
        }
    }
    node->joined = true;
    rebuild();
    announce(node);
}

/* The node closed its end: forward nothing more, but still read what it sent. */
static void cannot_write(struct node *node) {
    node->can_write = false;
    node->pending = false;
    rebuild();
}

/* -- the hot path -------------------------------------------------------- */
static void park(struct node *node, size_t n) {
    if (!node->pending_buf) {
        node->pending_buf = malloc(MAX_RECORD);
        if (!node->pending_buf) die("out of memory");
    }
    memcpy(node->pending_buf, buf, n); /* Python: bytes(record), a copy */
    node->pending_len = n;
    node->pending = true;
    list_push(&congested, node);
}

static void read_node(struct node *node) {
    ssize_t got = recv(node->fd, buf, MAX_RECORD, 0);
    if (got < 0) {
        if (would_block(errno) || errno == EINTR) return;
        drop(node);
        return;
    }
    if (got == 0) { /* EOF: the node left (or died) */
        drop(node);
        return;
    }
    size_t n = (size_t)got;
    if (!node->joined) {
        hello(node, n);
        return;
    }
    if (n % FRAME_SIZE) {
        drop(node); /* not our protocol: refuse rather than corrupt the bus */
        return;
    }
    double now = bus_time(); /* one bus time for every frame of a record */
    for (size_t off = 0; off < n; off += FRAME_SIZE) stamp(buf + off, now, node->node_id);
    bool lost = false;
    for (size_t i = 0; i < receivers.len; i++) {
        struct node *other = receivers.items[i];
        if (other == node) continue;
        switch (send_record(other->fd, buf, n)) {
        case SENT: break;
        case BLOCKED: park(other, n); break;
        case FAILED:
            other->can_write = false;
            other->pending = false;
            lost = true;
            break;
        }
    }
    if (node->echo && node->can_write) { /* the sender last: its echo means "on the bus for all" */
        switch (send_record(node->fd, buf, n)) {
        case SENT: break;
        case BLOCKED: park(node, n); break;
        case FAILED:
            node->can_write = false;
            lost = true;
            break;
        }
    }
    if (lost) rebuild();
    for (size_t i = 0; i < congested.len; i++) {
        struct epoll_event ev = {.events = EPOLLOUT, .data.fd = congested.items[i]->fd};
        if (epoll_ctl(ep_out, EPOLL_CTL_ADD, ev.data.fd, &ev) < 0) die("epoll_ctl(ADD) of a congested node");
    }
}

/* Wait until every parked record has been sent; read nobody meanwhile (back-pressure). */
static void flush_congested(void) {
    static struct epoll_event events[MAX_EVENTS];
    while (congested.len) {
        int n = epoll_wait(ep_out, events, MAX_EVENTS, -1);
        if (n < 0) {
            if (errno == EINTR) continue;
            die("epoll_wait (congested)");
        }
        for (int i = 0; i < n; i++) {
            struct node *node = node_of(events[i].data.fd);
            if (!node || !node->pending) continue;
            enum send_result r = send_record(node->fd, node->pending_buf, node->pending_len);
            if (r == BLOCKED) continue;
            if (r == FAILED) cannot_write(node);
            node->pending = false;
            (void)epoll_ctl(ep_out, EPOLL_CTL_DEL, node->fd, NULL);
        }
        size_t kept = 0;
        for (size_t i = 0; i < congested.len; i++) {
            struct node *c = congested.items[i];
            if (c->pending && node_of(c->fd) == c) congested.items[kept++] = c;
        }
        congested.len = kept;
    }
}

/* -- leaving ------------------------------------------------------------- */
/* Async-signal-safe (stat, unlink): the SIGTERM handler calls it. Python lets a stat error
 * other than "no such file" propagate; here any stat error means "not ours": leave it. */
static void remove_socket_file(void) {
    struct stat st;
    if (stat(chan_path, &st) < 0) return;
    if (st.st_ino == chan_ino && S_ISSOCK(st.st_mode)) unlink(chan_path);
}

/* Exit if no node is connected or queued; false if someone holds the lock (joining). */
static bool try_exit(void) {
    while (flock(dir_fd, LOCK_EX | LOCK_NB) < 0) {
        if (errno == EINTR) continue;
        if (would_block(errno)) return false;
        die("flock of the socket directory");
    }
    bool leave = accept_all() == 0;
    if (leave) {
        remove_socket_file();
        close(listener_fd);
        listener_fd = -1;
    }
    flock(dir_fd, LOCK_UN);
    return leave;
}

static void serve(void) {
    static struct epoll_event events[MAX_EVENTS];
    for (;;) {
        int n;
        if (n_nodes == 0) {
            if (try_exit()) return;
            n = epoll_wait(ep_in, events, MAX_EVENTS, WIRE_EXIT_RETRY_MS); /* a joiner holds the lock */
        } else {
            n = epoll_wait(ep_in, events, MAX_EVENTS, -1);
        }
        if (n < 0) {
            if (errno == EINTR) continue;
            die("epoll_wait");
        }
        for (int i = 0; i < n; i++) {
            int fd = events[i].data.fd;
            if (fd == listener_fd) {
                accept_all();
                continue;
            }
            struct node *node = node_of(fd);
            if (!node) continue;
            if (events[i].events & EPOLLIN) {
                read_node(node);
                if (congested.len) flush_congested();
            } else if (events[i].events & (EPOLLHUP | EPOLLERR)) {
                drop(node);
            }
        }
    }
}

static void on_sigterm(int signum) {
    (void)signum;
    remove_socket_file();
    _exit(0);
}

/* os.path.dirname(path) or "." */
static char *python_dirname(const char *path) {
    const char *slash = strrchr(path, '/');
    if (!slash) return strdup(".");
    size_t len = (size_t)(slash - path) + 1; /* head, with its trailing slash(es) */
    char *head = strndup(path, len);
    if (!head) return NULL;
    size_t all_slashes = strspn(head, "/");
    if (all_slashes != len) /* rstrip the slashes, unless the head is all slashes */
        while (len > 0 && head[len - 1] == '/') head[--len] = '\0';
    return head;
}

int main(int argc, char **argv) {
    /* The Python interpreter ignores SIGPIPE; so do we (every send also says MSG_NOSIGNAL). */
    signal(SIGPIPE, SIG_IGN);
    if (argc != 2) {
        fprintf(stderr, "usage: ddmr-canbus-broker CHANNEL_PATH\n");
        return 2;
    }
    chan_path = argv[1];
    char *dir = python_dirname(chan_path);
    if (!dir) die("out of memory");
    dir_fd = open(dir, O_RDONLY | O_DIRECTORY | O_CLOEXEC);
    if (dir_fd < 0) {
        fprintf(stderr, "cannot open the directory %s of the CAN channel socket %s: [Errno %d] %s\n", dir,
                chan_path, errno, strerror(errno));
        return 1;
    }
    free(dir);
    /* Non-blocking from the start (Python: setblocking(False) after listen; same effect). */
    listener_fd = socket(AF_UNIX, SOCK_SEQPACKET | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
    if (listener_fd < 0) die("socket");
    struct sockaddr_un addr;
    memset(&addr, 0, sizeof addr);
    addr.sun_family = AF_UNIX;
    size_t path_len = strlen(chan_path);
    if (path_len > sizeof addr.sun_path) { /* CPython's check and message */
        fprintf(stderr, "cannot bind the CAN channel socket %s: AF_UNIX path too long\n", chan_path);
        return 1;
    }
    memcpy(addr.sun_path, chan_path, path_len);
    if (bind(listener_fd, (struct sockaddr *)&addr, (socklen_t)(offsetof(struct sockaddr_un, sun_path) + path_len)) <
        0) {
        fprintf(stderr, "cannot bind the CAN channel socket %s: [Errno %d] %s\n", chan_path, errno, strerror(errno));
        return 1;
    }
    /* Python stats the file in the detached child, after chdir("/"); here before the fork, so
     * that a failure is reported to the spawning node instead of after "ready". */
    struct stat st;
    if (stat(chan_path, &st) < 0) die("stat of the bound socket");
    chan_ino = st.st_ino;
    if (listen(listener_fd, WIRE_LISTEN_BACKLOG) < 0) die("listen");
    /* SIGTERM is blocked from before the fork until the child's handler is in place: Python's
     * child has a window in which SIGTERM kills it by default (socket file left behind). */
    sigset_t term_set, old_set;
    sigemptyset(&term_set);
    sigaddset(&term_set, SIGTERM);
    sigprocmask(SIG_BLOCK, &term_set, &old_set);
    fflush(NULL);
    pid_t pid = fork();
    if (pid < 0) die("fork");
    if (pid) { /* the launcher: report and leave, so the spawning node reaps us at once */
        printf("ready %ld\n", (long)pid);
        fflush(stdout);
        _exit(0);
    }
    setsid();
    int devnull = open("/dev/null", O_RDWR);
    if (devnull >= 0) {
        for (int fd = 0; fd < 3; fd++) dup2(devnull, fd);
        if (devnull > 2) close(devnull);
    }
    if (chdir("/") < 0) die("chdir /");
    ep_in = epoll_create1(EPOLL_CLOEXEC);
    ep_out = epoll_create1(EPOLL_CLOEXEC);
    if (ep_in < 0 || ep_out < 0) die("epoll_create1");
    struct epoll_event ev = {.events = EPOLLIN, .data.fd = listener_fd};
    if (epoll_ctl(ep_in, EPOLL_CTL_ADD, listener_fd, &ev) < 0) die("epoll_ctl(ADD) of the listener");
    struct sigaction term;
    memset(&term, 0, sizeof term);
    term.sa_handler = on_sigterm;
    sigemptyset(&term.sa_mask);
    sigaction(SIGTERM, &term, NULL);
    signal(SIGINT, SIG_IGN);
    signal(SIGHUP, SIG_IGN);
    sigprocmask(SIG_SETMASK, &old_set, NULL);
    serve();
    return 0;
}
