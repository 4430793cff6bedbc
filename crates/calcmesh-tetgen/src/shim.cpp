// calcmesh-tetgen's C shim over TetGen 1.5 (compiled by build.rs together with TetGen's own
// sources, which are NOT part of this repository).
//
// One entry point takes flat arrays and a switch string, fills TetGen's `tetgenio`, runs
// `tetrahedralize` and hands back pointers into the output `tetgenio`. Every C++ exception
// (TetGen throws an int error code) is caught here: nothing unwinds into Rust.

#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <exception>
#include <new>

#include "tetgen.h"

namespace {

struct Handle {
    tetgenio in;
    tetgenio addin;
    tetgenio out;
};

void set_message(char *msg, size_t msg_len, const char *text) {
    if (msg == NULL || msg_len == 0) {
        return;
    }
    std::strncpy(msg, text, msg_len - 1);
    msg[msg_len - 1] = '\0';
}

// Fills `h->in` / `h->addin`. Throws std::bad_alloc on failure; every list is owned by the
// tetgenio (allocated with new[], freed by its destructor), and counts are set only for
// lists that are fully initialised, so a partial fill is freed correctly.
void fill_input(Handle *h, int32_t npoints, const double *points, int32_t ntri, const int32_t *tris,
                const int32_t *tri_markers, int32_t nholes, const double *holes, int32_t nregions,
                const double *regions, int32_t nextra, const double *extra) {
    tetgenio &in = h->in;
    in.firstnumber = 0;
    in.mesh_dim = 3;

    in.pointlist = new double[(size_t)npoints * 3];
    std::memcpy(in.pointlist, points, sizeof(double) * (size_t)npoints * 3);
    in.numberofpoints = npoints;

    if (ntri > 0) {
        in.facetlist = new tetgenio::facet[(size_t)ntri];
        for (int32_t i = 0; i < ntri; i++) {
            tetgenio::init(&in.facetlist[i]);
        }
        in.numberoffacets = ntri;
        for (int32_t i = 0; i < ntri; i++) {
            tetgenio::facet *f = &in.facetlist[i];
            f->polygonlist = new tetgenio::polygon[1];
            tetgenio::init(&f->polygonlist[0]);
            f->numberofpolygons = 1;
            tetgenio::polygon *p = &f->polygonlist[0];
            p->vertexlist = new int[3];
            p->vertexlist[0] = tris[3 * (size_t)i];
            p->vertexlist[1] = tris[3 * (size_t)i + 1];
            p->vertexlist[2] = tris[3 * (size_t)i + 2];
            p->numberofvertices = 3;
        }
        if (tri_markers != NULL) {
            in.facetmarkerlist = new int[(size_t)ntri];
            for (int32_t i = 0; i < ntri; i++) {
                in.facetmarkerlist[i] = tri_markers[i];
            }
        }
    }

    if (nholes > 0) {
        in.holelist = new double[(size_t)nholes * 3];
        std::memcpy(in.holelist, holes, sizeof(double) * (size_t)nholes * 3);
        in.numberofholes = nholes;
    }

    if (nregions > 0) {
        in.regionlist = new double[(size_t)nregions * 5];
        std::memcpy(in.regionlist, regions, sizeof(double) * (size_t)nregions * 5);
        in.numberofregions = nregions;
    }

    if (nextra > 0) {
        tetgenio &add = h->addin;
        add.firstnumber = 0;
        add.mesh_dim = 3;
        add.pointlist = new double[(size_t)nextra * 3];
        std::memcpy(add.pointlist, extra, sizeof(double) * (size_t)nextra * 3);
        add.numberofpoints = nextra;
    }
}

}  // namespace

extern "C" {

// Output of one run: pointers into the output tetgenio, valid until cm_tetgen_free(handle).
struct cm_tet_out {
    int32_t npoints;
    const double *points;  // 3 per point
    int32_t ntets;
    int32_t ncorners;
    const int32_t *tets;  // ncorners per tet
    int32_t nattr;
    const double *attrs;        // nattr per tet, or NULL
    const int32_t *neighbors;   // 4 per tet, or NULL
    int32_t nfaces;
    const int32_t *faces;         // 3 per face
    const int32_t *face_markers;  // 1 per face, or NULL
};

// Error codes other than TetGen's own (which are positive).
enum {
    CM_OK = 0,
    CM_UNKNOWN_EXCEPTION = -1,
    CM_STD_EXCEPTION = -2,
    CM_STATUS = -3,
    CM_THREW_ZERO = -4,
};

// Line-buffer stdout so that TetGen's messages reach a pipe line by line (a child that
// crashes keeps what it printed).
void cm_tetgen_line_buffer_stdout(void) { std::setvbuf(stdout, NULL, _IOLBF, 0); }

void cm_tetgen_flush(void) { std::fflush(NULL); }

void cm_tetgen_free(void *handle) {
    try {
        delete static_cast<Handle *>(handle);
    } catch (...) {
    }
}

// Runs TetGen. Returns 0 and sets *handle / *out on success; otherwise an error code:
// TetGen's thrown code (1 out of memory, 2 internal error, 3 self-intersection, 4 small
// feature, 5 close facets, 10 input error), or a negative CM_* code, with `msg` filled.
// `tri_markers`, `holes`, `regions` (5 doubles each: x y z attribute max_volume) and
// `extra` may be NULL when their count is 0 (tri_markers: NULL for none).
int32_t cm_tetgen_run(const char *switches, int32_t npoints, const double *points, int32_t ntri,
                      const int32_t *tris, const int32_t *tri_markers, int32_t nholes, const double *holes,
                      int32_t nregions, const double *regions, int32_t nextra, const double *extra,
                      void **handle, struct cm_tet_out *out, char *msg, size_t msg_len) {
    *handle = NULL;
    std::memset(out, 0, sizeof(*out));
    set_message(msg, msg_len, "");
    Handle *h = NULL;
    int32_t code = CM_OK;
    try {
        h = new Handle();
        fill_input(h, npoints, points, ntri, tris, tri_markers, nholes, holes, nregions, regions, nextra,
                   extra);
        int status = tetrahedralize(switches, &h->in, &h->out, nextra > 0 ? &h->addin : NULL, NULL, NULL);
        if (status != 0) {
            code = CM_STATUS;
            set_message(msg, msg_len,
                        "TetGen refused the input: its bounding box is flat (zero extent along x, y or z)");
        }
    } catch (int thrown) {
        code = thrown == 0 ? CM_THREW_ZERO : (int32_t)thrown;
        if (thrown == 0) {
            set_message(msg, msg_len, "TetGen stopped without an error code (help or usage requested?)");
        }
    } catch (const std::bad_alloc &) {
        code = 1;
    } catch (const std::exception &e) {
        code = CM_STD_EXCEPTION;
        set_message(msg, msg_len, e.what());
    } catch (...) {
        code = CM_UNKNOWN_EXCEPTION;
        set_message(msg, msg_len, "TetGen threw an unknown C++ exception");
    }
    std::fflush(NULL);
    if (code != CM_OK) {
        cm_tetgen_free(h);
        return code;
    }
    tetgenio &o = h->out;
    out->npoints = o.numberofpoints;
    out->points = o.pointlist;
    out->ntets = o.numberoftetrahedra;
    out->ncorners = o.numberofcorners;
    out->tets = o.tetrahedronlist;
    out->nattr = o.tetrahedronattributelist != NULL ? o.numberoftetrahedronattributes : 0;
    out->attrs = o.tetrahedronattributelist;
    out->neighbors = o.neighborlist;
    out->nfaces = o.trifacelist != NULL ? o.numberoftrifaces : 0;
    out->faces = o.trifacelist;
    out->face_markers = o.trifacemarkerlist;
    *handle = h;
    return CM_OK;
}

}  // extern "C"
